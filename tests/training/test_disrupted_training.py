"""Training under SPEC §6b disruptions: the rows' worlds in the env are the mixture's draws,
rows draw again when they restart (and only then), runs are deterministic and resumable, and
on a tiny case training under a disruption beats training without it on the disrupted ECT."""

import dataclasses
import math

import pytest
import torch

from harvest_core.sim.disruption import NEVER
from harvest_core.sim.env import BatchedEnv
from harvest_core.training import ppo
from harvest_core.training.config import DisruptionConfig
from harvest_core.training.disrupted import MAX_NOMINAL_SHARE, DisruptedTraining, apply_rows, evaluate_rows
from harvest_core.training.disruption_mixture import NOMINAL, Mixture
from harvest_core.training.ppo import make_network, train
from harvest_core.training.run_state import RunState


def _rows_world(env, state):
    d = state.disruption
    st = env.tensors
    return d.k / st.k, d.bandwidth / st.bandwidth, d.data / st.data


def test_the_env_runs_each_rows_draw(tiny_scenario):
    cfg = DisruptionConfig(("environment-uniform:0.3", "failure:0.5", "delay:2", "action-uniform:0.1"))
    mix = Mixture(cfg, tiny_scenario.n_agents, tiny_scenario.n_targets)
    rows = mix.draw(64, torch.Generator().manual_seed(0), nominal_steps=4)
    env = BatchedEnv(tiny_scenario, 64)
    state = apply_rows(env, env.initial_state(), None, rows)
    k, bandwidth, data = _rows_world(env, state)
    torch.testing.assert_close(torch.stack([k, bandwidth, data], dim=1), rows.factors, rtol=1e-12, atol=0)
    d = state.disruption
    failing = rows.failure_agent >= 0
    assert torch.equal(d.stop_step[failing, 0], rows.failure_step[failing])  # one agent: agent 0
    assert torch.all(d.stop_step[~failing] == NEVER)
    assert torch.equal(d.delay, rows.delay) and torch.equal(d.action_noise, rows.action_noise)


def test_only_restarting_rows_draw_again(tiny_scenario):
    cfg = DisruptionConfig(("environment-uniform:0.3",), nominal_share=0.0)
    env = BatchedEnv(tiny_scenario, 8)
    training = DisruptedTraining(tiny_scenario, cfg, 8, seed=0, nominal_steps=4)
    gen = torch.Generator().manual_seed(1)
    state = training.start(env, env.initial_state(), gen)
    before = torch.stack(_rows_world(env, state), dim=1)
    mask = torch.tensor([False, True, False, False, True, False, False, True])
    after_state = training.restart(env, env.reset_where(state, mask), mask.nonzero().squeeze(1), gen)
    after = torch.stack(_rows_world(env, after_state), dim=1)
    assert torch.equal(after[~mask], before[~mask])
    assert bool((after[mask] != before[mask]).all())
    torch.testing.assert_close(after, training.rows.factors, rtol=1e-12, atol=0)


def test_autoreset_redraws_during_training(tiny_scenario, tiny_config):
    """Every row that ended during a rollout runs a new draw afterwards; none that did not."""
    # Wide factors (data 0.1 to 1.9 times) and 3 steps: some rows end, some do not.
    disrupt = DisruptionConfig(("environment-uniform:0.9",), nominal_share=0.0)
    cfg = dataclasses.replace(tiny_config, disrupt=disrupt, total_steps=256, rollout_steps=3)
    run = RunState(tiny_scenario, cfg)
    first = run.disrupted.rows.factors.clone()
    roll = ppo.collect_rollout(run)
    ended = roll["ended"].any(dim=0)
    assert bool(ended.any()) and not bool(ended.all())
    now = run.disrupted.rows.factors
    assert torch.equal(now[~ended], first[~ended])
    assert bool((now[ended] != first[ended]).any(dim=(1, 2)).all())
    k, bandwidth, data = _rows_world(run.env, run.state)
    torch.testing.assert_close(torch.stack([k, bandwidth, data], dim=1), now, rtol=1e-12, atol=0)


@pytest.mark.parametrize("privileged", [False, True], ids=["critic", "privileged-critic"])
def test_disrupted_run_is_deterministic_and_resumes_bit_for_bit(tiny_scenario, tiny_config, tmp_path, privileged):
    disrupt = DisruptionConfig(
        ("environment-uniform:0.3", "delay:1", "dropout:0.2", "action-uniform:0.05", "uniform:0.05"),
        adversarial_every=2,
        adversarial_vertices=8,
        eval_episodes=8,
        privileged_critic=privileged,
    )
    cfg = dataclasses.replace(tiny_config, total_steps=16 * 16 * 4, disrupt=disrupt, eval_every=2, keep_best=False)
    a, b = train(tiny_scenario, cfg), train(tiny_scenario, cfg)
    assert all(torch.equal(x, y) for x, y in zip(a.net.state_dict().values(), b.net.state_dict().values(), strict=True))
    half = tmp_path / "half.ckpt.pt"
    train(tiny_scenario, cfg, checkpoint=half, stop_after=2)
    resumed = train(tiny_scenario, cfg, resume=half)
    assert all(
        torch.equal(x, y) for x, y in zip(a.net.state_dict().values(), resumed.net.state_dict().values(), strict=True)
    )
    assert [r["train_ect"] for r in resumed.curve] == [r["train_ect"] for r in a.curve]
    assert [r["value_loss"] for r in resumed.curve] == [r["value_loss"] for r in a.curve]
    evaluated = [r for r in a.curve if "eval_disrupted_ect" in r]
    assert evaluated and all(math.isfinite(r["eval_disrupted_ect"]) for r in evaluated)
    assert any("worst_environment-uniform:0.3" in r for r in a.curve)


def test_evaluate_rows_matches_the_env_outcome_of_each_row_alone(tiny_scenario):
    """The batched evaluation of different rows equals each row run alone in its own world."""
    cfg = DisruptionConfig(("environment-uniform:0.4", "delay:1"), nominal_share=0.0)
    rows = Mixture(cfg, 1, 1).draw(6, torch.Generator().manual_seed(4), nominal_steps=4)
    net = make_network(tiny_scenario, ppo.PPOConfig(hidden=(8,), critic_hidden=(8,)))
    together = evaluate_rows(tiny_scenario, net, rows, torch.Generator().manual_seed(0))
    for i in range(6):
        one = rows.rows(torch.tensor([i]))
        factors = one.factors[0]
        world = tiny_scenario.model_copy(
            update={
                "targets": [
                    t.model_copy(
                        update={
                            "k": t.k * float(factors[0, j]),
                            "bandwidth": t.bandwidth * float(factors[1, j]),
                            "data": t.data * float(factors[2, j]),
                        }
                    )
                    for j, t in enumerate(tiny_scenario.targets)
                ]
            }
        )
        alone = evaluate_rows(world, net, one._replace(factors=torch.ones_like(one.factors)), torch.Generator())
        assert float(together[i]) == pytest.approx(float(alone[0]), rel=1e-9)


def test_training_under_disruption_improves_the_disrupted_ect(tiny_scenario, tiny_config):
    """Fixed seed, same budget: the policy trained under environment-uniform 0.8 has a lower
    mean ECT on disrupted worlds than the one trained without (the plain one flies straight
    home and, in a world with less rate and more data, finishes far from the target)."""
    base = dataclasses.replace(tiny_config, total_steps=16 * 16 * 40, lr=1e-2, eval_every=5)
    disrupt = DisruptionConfig(("environment-uniform:0.8",), nominal_share=0.25, eval_episodes=32)
    plain = train(tiny_scenario, base)
    robust = train(tiny_scenario, dataclasses.replace(base, disrupt=disrupt))
    test_rows = Mixture(dataclasses.replace(disrupt, nominal_share=0.0), 1, 1).draw(
        256, torch.Generator().manual_seed(99), nominal_steps=4
    )
    plain_ect = evaluate_rows(tiny_scenario, plain.net, test_rows, torch.Generator()).mean().item()
    robust_ect = evaluate_rows(tiny_scenario, robust.net, test_rows, torch.Generator()).mean().item()
    assert robust_ect < 0.85 * plain_ect, (plain_ect, robust_ect)


def test_best_worst_weight_scores_the_searched_worst_case(tiny_scenario, tiny_config):
    """With a worst-case weight, a search's update is scored (1 - w) x the evaluation score +
    w x the worst ECT found; updates without a search are no candidates (score as before), and
    the last update searches so that it can be compared."""
    w = 0.4
    disrupt = DisruptionConfig(
        ("environment-uniform:0.5", "failure:0.5"),
        nominal_share=0.5,
        adversarial_every=3,
        adversarial_vertices=8,
        eval_episodes=8,
        best_worst_weight=w,
    )
    cfg = dataclasses.replace(tiny_config, total_steps=16 * 16 * 7, disrupt=disrupt, eval_every=1)
    curve = train(tiny_scenario, cfg).curve
    searched = [r for r in curve if any(k.startswith("worst_") for k in r)]
    assert [r["update"] for r in searched] == [3, 6, 7]
    for r in curve:
        mix = 0.5 * r["eval_ect"] + 0.5 * r["eval_disrupted_ect"]
        if r in searched:
            worst = max(r["worst_environment-uniform:0.5"], r["worst_failure:0.5"])
            assert r["eval_score"] == pytest.approx((1 - w) * mix + w * worst, rel=1e-12)
        else:
            assert r["eval_score"] == pytest.approx(mix, rel=1e-12)
    with pytest.raises(ValueError, match="needs the adversarial search"):
        DisruptionConfig(("environment-uniform:0.5",), best_worst_weight=0.5)


def test_rho_bound_coef_pulls_a_mean_rho_far_above_the_limit_back(tiny_scenario, tiny_config):
    """polar_clip with the mean rho output at 3 (rho_max 1): every sample flies at full speed,
    so PPO alone leaves the output where it is; the bound penalty brings it to the limit."""
    base = dataclasses.replace(tiny_config, total_steps=16 * 16 * 16, init_rho_bias=3.0, init_log_std=-3.0, lr=1e-2)
    obs = BatchedEnv(tiny_scenario, 1).observe(BatchedEnv(tiny_scenario, 1).initial_state()).to(torch.float32)

    def rho_out(coef: float) -> float:
        net = train(tiny_scenario, dataclasses.replace(base, rho_bound_coef=coef, keep_best=False)).net
        with torch.no_grad():
            return float(net.mean_output(obs)[0, 0])

    free, bound = rho_out(0.0), rho_out(1.0)
    assert free > 2.5, free
    assert bound < 1.3, bound


def test_the_nominal_share_follows_the_nominal_constraint(tiny_scenario):
    """A dual step per evaluation: the share of undisrupted rows rises by step x the relative
    excess over the cap, never under the configured share nor over 0.95; the draws use it,
    and a checkpoint keeps it."""
    cfg = DisruptionConfig(("delay:1",), nominal_share=0.3, best_nominal_max=10.0, nominal_share_step=5.0)
    training = DisruptedTraining(tiny_scenario, cfg, 4, seed=0, nominal_steps=4)
    assert training.adapt_nominal_share(11.0) == pytest.approx(0.8)
    rows = training.mixture.draw(20_000, torch.Generator().manual_seed(0), nominal_steps=4)
    assert float((rows.component == NOMINAL).double().mean()) == pytest.approx(0.8, abs=0.01)
    assert training.adapt_nominal_share(11.0) == MAX_NOMINAL_SHARE
    saved = training.payload()
    assert training.adapt_nominal_share(9.0) == pytest.approx(MAX_NOMINAL_SHARE - 0.5)
    assert training.adapt_nominal_share(5.0) == 0.3
    training.restore(saved)
    assert training.mixture.nominal_share == MAX_NOMINAL_SHARE
    fixed = DisruptedTraining(tiny_scenario, dataclasses.replace(cfg, nominal_share_step=0.0), 4, 0, 4)
    assert fixed.adapt_nominal_share(20.0) == 0.3
    with pytest.raises(ValueError, match="set it"):
        DisruptionConfig(("delay:1",), nominal_share_step=1.0)


def test_best_worst_max_keeps_only_updates_whose_search_met_the_bars(tiny_scenario, tiny_config):
    """With worst-case bars, an update is a candidate only where its search found each named
    component's worst ECT within RATIO x its nominal ECT; the kept parameters are the best
    candidate's, and with bars no update meets the last parameters are written."""
    disrupt = DisruptionConfig(
        ("environment-uniform:0.5",), nominal_share=0.5, adversarial_every=2, adversarial_vertices=8, eval_episodes=8
    )
    base = dataclasses.replace(tiny_config, total_steps=16 * 16 * 9, disrupt=disrupt, eval_every=1)
    plain = train(tiny_scenario, base)
    ratios = [
        r["worst_environment-uniform:0.5"] / r["eval_ect"] for r in plain.curve if "worst_environment-uniform:0.5" in r
    ]
    # A bar between the searched updates' ratios: some are candidates, some not.
    bar = sorted(ratios)[len(ratios) // 2]
    bars = (f"environment-uniform:0.5={bar!r}",)
    cfg = dataclasses.replace(base, disrupt=dataclasses.replace(disrupt, best_worst_max=bars))
    result = train(tiny_scenario, cfg)
    candidates = []
    for r in result.curve:
        if "worst_environment-uniform:0.5" not in r:
            assert r.get("eval_eligible", 0.0) == 0.0  # no search, no candidate
            continue
        met = r["worst_environment-uniform:0.5"] <= bar * r["eval_ect"]
        assert r["eval_eligible"] == float(met)
        if met:
            candidates.append(r)
    assert candidates and len(candidates) < len([r for r in result.curve if "worst_environment-uniform:0.5" in r])
    best = min(candidates, key=lambda r: r["eval_score"])
    assert result.nominal_ect == pytest.approx(best["eval_ect"], rel=1e-9)
    # Training is the same run: only the selection differs.
    assert [r["train_ect"] for r in result.curve] == [r["train_ect"] for r in plain.curve]
    # The one agent's failure never completes (worst ECT inf): no update meets a bar on it.
    with_failure = dataclasses.replace(disrupt, components=("environment-uniform:0.5", "failure:0.5"))
    never = dataclasses.replace(base, disrupt=dataclasses.replace(with_failure, best_worst_max=("failure:0.5=100",)))
    last = train(tiny_scenario, never)
    assert not any(r.get("eval_eligible") for r in last.curve)
    assert last.nominal_ect == last.final_ect


@pytest.mark.parametrize(
    "bars, words",
    [
        (("failure:0.5",), "NAME:EPS=RATIO"),
        (("failure:0.5=x",), "not a number"),
        (("failure:0.5=0",), "positive"),
        (("failure:0.3=2",), "not a searched component"),
        (("delay:1=2",), "not a searched component"),
        (("warp:1=2",), "cannot train under"),
    ],
)
def test_best_worst_max_refuses_malformed_bars(bars, words):
    with pytest.raises(ValueError, match=words):
        DisruptionConfig(("failure:0.5", "delay:1"), adversarial_every=5, best_worst_max=bars)
    with pytest.raises(ValueError, match="needs the adversarial search"):
        DisruptionConfig(("failure:0.5",), best_worst_max=("failure:0.5=2",))
