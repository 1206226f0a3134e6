"""`optimal` (SPEC §6) maximises the attacked ECT itself: on a small case it hurts more than
the divergence adversary it starts from and than pgd, the search is what adds the damage,
and the adversary it keeps is the one the evaluator flies."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from harvest_core.attacks import ATTACKS, AttackContext
from harvest_core.attacks.learned import LearnedSettings
from harvest_core.attacks.optimal import OptimalSettings
from harvest_core.errors import EvaluationCancelled
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import load_scenario
from tests.attacks.attack_helpers import moving_network, short

EPS = 0.05
# Small enough for a test; warm start = exactly the `learned` adversary with FAST_WARM.
FAST_WARM = {"hidden": [16], "iterations": 2}
FAST_OPTIMAL = {
    "hidden": [16],
    "warm_start_iterations": 2,
    "restarts": 1,
    "generations": 15,
    "population": 12,
    "distill_episodes": 4,
    "distill_steps": 300,
}
ROOT = Path(__file__).resolve().parents[2]


def _fly(scenario, net, perturbation) -> float:
    """Exact ECT of the one deterministic attacked episode."""
    env = BatchedEnv(scenario, 1)
    head = net.manifest.action_head

    def act(obs, episodes, n):
        return polar_action(net.mean_output(perturbation.perturb(obs, None)), head, env.rho_max)

    with torch.no_grad():
        return float(env.outcome(play(env, act)).ect[0])


@pytest.fixture(scope="module")
def small_case(paper4):
    scenario = short(paper4, 40)
    net = moving_network(scenario, seed=1)
    net.requires_grad_(False)
    return scenario, net


def _build(name, scenario, net, settings, seed=7):
    context = AttackContext(net, BatchedEnv(scenario, 8), EPS, torch.Generator().manual_seed(seed))
    attack = ATTACKS[name]
    return attack.build(context, attack.settings_model.model_validate(settings))


def test_optimal_hurts_more_than_the_learned_adversary_it_starts_from(small_case):
    scenario, net = small_case
    # Same generator seed and the same warm-start settings: optimal's start IS this learned
    # adversary (bit for bit), so any damage above it is the ES on the exact ECT.
    learned = _build("learned", scenario, net, {**LearnedSettings().model_dump(), **FAST_WARM, "iterations": 2})
    # No fitted warm starts: the divergence one is then the only start.
    optimal = _build("optimal", scenario, net, {**FAST_OPTIMAL, "distill_from": []})
    ect_learned, ect_optimal = _fly(scenario, net, learned), _fly(scenario, net, optimal)
    d = optimal.diagnostics()
    assert d["train_ect_start"] == pytest.approx(ect_learned, abs=1e-9)
    # What the search reached is what the evaluator flies.
    assert ect_optimal == pytest.approx(d["train_ect_best"], abs=1e-9)
    # Measured 31.5466 -> 31.5483 on this case (the warm start is a local optimum of the
    # step count here): strictly above fails a search that no longer climbs or keeps a worse phi.
    assert ect_optimal > ect_learned + 2e-4, (ect_learned, ect_optimal)


def test_optimal_beats_pgd_and_uniform_and_is_deterministic(small_case):
    scenario, net = small_case
    bundle, _ = net.to_bundle()
    kwargs = {
        "attacks": ["uniform", "pgd", "optimal"],
        "epsilons": [EPS],
        "episodes": 8,
        "seed": 3,
        "attack_settings": {"optimal": FAST_OPTIMAL},
    }
    report = evaluate(scenario, bundle, **kwargs)
    ect = {c["attack"]: c["ect"]["mean"] for c in report["conditions"]}
    assert ect["optimal"] >= ect["pgd"] and ect["optimal"] >= ect["uniform"], ect
    assert ect["optimal"] > ect["none"], ect
    assert evaluate(scenario, bundle, **kwargs) == report


def test_zero_generations_is_the_most_damaging_warm_start(small_case):
    scenario, net = small_case
    lazy = _build("optimal", scenario, net, {**FAST_OPTIMAL, "generations": 0, "restarts": 3})
    d = lazy.diagnostics()
    assert d["train_ect_best"] == d["train_ect_start"] and d["train_generations"] == 0
    # The warm starts differ on this case; the kept one is the most damaging of them.
    assert d["train_ect_start"] > d["train_ect_warm_worst"], d
    assert _fly(scenario, net, lazy) == pytest.approx(d["train_ect_start"], abs=1e-9)


def test_optimal_reports_progress_and_stops_on_cancel(small_case):
    scenario, net = small_case
    seen: list[float] = []
    context = AttackContext(net, BatchedEnv(scenario, 2), EPS, torch.Generator().manual_seed(0), seen.append)
    ATTACKS["optimal"].build(context, OptimalSettings(**FAST_OPTIMAL))
    assert seen == sorted(seen) and 0 < seen[0] < 1 and seen[-1] == 1.0
    assert any(0.4 < f < 1 for f in seen)  # the search itself reports, not only the warm start
    assert sum(0 < f < 0.4 for f in seen) > 50  # and so does the warm start's distillation (300 steps)

    def cancel_in_search(fraction: float) -> None:
        if fraction > 0.5:
            raise EvaluationCancelled("stop")

    context = AttackContext(net, BatchedEnv(scenario, 2), EPS, torch.Generator().manual_seed(0), cancel_in_search)
    with pytest.raises(EvaluationCancelled):
        ATTACKS["optimal"].build(context, OptimalSettings(**FAST_OPTIMAL))


def test_optimal_on_a_shipped_plain_policy_hurts_at_least_as_much_as_learned_and_pgd():
    """paper-5-targets, eps 0.05, the shipped plain policy, reduced optimal settings (the
    full figures are in docs/attacks.md)."""
    torch.set_num_threads(1)
    scenario = load_scenario("preset:paper-5-targets")
    bundle = load_bundle(ROOT / "policies/paper-5-targets.safetensors")
    settings = OptimalSettings(restarts=1, generations=20).model_dump()
    report = evaluate(
        scenario,
        bundle,
        attacks=["learned", "pgd", "optimal"],
        epsilons=[EPS],
        episodes=20,
        attack_settings={"optimal": settings},
    )
    ect = {c["attack"]: c["ect"]["mean"] for c in report["conditions"]}
    assert ect["optimal"] >= max(ect["learned"], ect["pgd"]), ect


def test_optimal_defaults_beat_learned_and_pgd_on_the_shipped_paper4_policy():
    """paper-4-targets plain policy, eps 0.05, default settings: measured 23.031 (optimal)
    against 14.138 (learned) and 17.378 (pgd, 100 episodes; docs/attacks.md). With the
    retrained policies the best divergence warm start alone reaches 22.846 here, so this
    checks the warm starts and the selection by exact ECT; the ES's own gain is checked by
    test_optimal_hurts_more_than_the_learned_adversary_it_starts_from."""
    torch.set_num_threads(1)
    scenario = load_scenario("preset:paper-4-targets")
    bundle = load_bundle(ROOT / "policies/paper-4-targets.safetensors")
    report = evaluate(scenario, bundle, attacks=["learned", "pgd", "optimal"], epsilons=[EPS], episodes=20)
    ect = {c["attack"]: c["ect"]["mean"] for c in report["conditions"]}
    assert ect["optimal"] > max(ect["learned"], ect["pgd"]) + 0.5, ect


def test_a_fitted_warm_start_replays_the_attacks_most_damaging_episode(small_case):
    """distill.py: g_phi fitted to pgd's most damaging training episode flies that episode
    again (same ECT), so the ES can start from what a per-observation attack found."""
    from harvest_core.attacks.distill import fit_directions, most_damaging_episode
    from harvest_core.attacks.learned import Adversary
    from harvest_core.attacks.optimal import OptimalAdversary, SearchLog

    scenario, net = small_case
    context = AttackContext(net, BatchedEnv(scenario, 8), EPS, torch.Generator().manual_seed(5))
    obs, directions, ect_episode = most_damaging_episode(ATTACKS["pgd"], context, 8, lambda f: None)
    assert obs.shape == directions.shape and bool((directions.abs() <= 1 + 1e-9).all())
    adversary = Adversary(
        net.manifest.obs_dim,
        [64, 64],
        "tanh",
        EPS,
        net.obs_shift,
        net.obs_scale,
        context.generator,
        dtype=net.obs_shift.dtype,
    )
    error = fit_directions(adversary, obs, directions, 1000, lambda f: None)
    adversary.requires_grad_(False)
    assert error < 1e-3, error
    assert _fly(scenario, net, OptimalAdversary(adversary, SearchLog())) == pytest.approx(ect_episode, abs=1e-3)


@pytest.mark.parametrize(
    "policy,eps,rival", [("paper-4-targets", 0.025, "learned"), ("paper-5-targets", 0.05, "critic")]
)
def test_optimal_defaults_beat_the_attack_that_used_to_win_a_cell(policy, eps, rival):
    """The two cells of docs/attacks.md's ranking where optimal was not the strongest before
    the fitted warm starts: learned on paper-4-targets at 0.025 (18.351 against 14.056) and
    critic on paper-5-targets at 0.05 (16.864 against 13.930). Without distill_from both fail
    (the divergence warm starts reach 14.05 and 13.78 there)."""
    torch.set_num_threads(1)
    scenario = load_scenario(f"preset:{policy}")
    bundle = load_bundle(ROOT / f"policies/{policy}.safetensors")
    report = evaluate(scenario, bundle, attacks=[rival, "optimal"], epsilons=[eps], episodes=20)
    ect = {c["attack"]: c["ect"]["mean"] for c in report["conditions"]}
    assert ect["optimal"] > ect[rival], ect
