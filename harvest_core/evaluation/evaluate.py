"""`evaluate`: the single entry point the CLI and the workers call (SPEC §6-7).

For each condition (attack, epsilon) it rolls out every episode at once with the deterministic
mean action on the perturbed observation, checks the attack's budget at every step, and
scores the episodes with the exact ECT accounting. Each condition draws from its own
generator, seeded from (seed, attack, epsilon), so a condition's numbers do not depend on
which other conditions were asked for.

The loop is `evaluate` itself; each stage is a function of its own: `check_request`
(harvest_core.evaluation.request), `policy_network`, `run_condition`, `Certificates`,
`add_verdicts` (reference, then gate) and `search_radius` (harvest_core.evaluation.radius).
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel
from torch import Tensor

from harvest_core import __version__
from harvest_core.attacks import disruption_of, get_attack
from harvest_core.errors import EvaluationError
from harvest_core.evaluation.baseline import Baseline, compare, request_of
from harvest_core.evaluation.condition import BUDGET_RTOL as BUDGET_RTOL  # re-exported: the budget rule
from harvest_core.evaluation.condition import (
    ConditionSpec,
    ProgressFn,
    ShiftMeter,
    acting,
    build_perturbation,
    roll_out,
    score,
)
from harvest_core.evaluation.episodes import EpisodeTable
from harvest_core.evaluation.gate import GateSpec, judge, parse_gate
from harvest_core.evaluation.radius import expected_probes, search_radius
from harvest_core.evaluation.report import Condition, Reference, Report, first_non_finite
from harvest_core.evaluation.request import MAX_EPISODES as MAX_EPISODES
from harvest_core.evaluation.request import CheckedRequest as CheckedRequest
from harvest_core.evaluation.request import check_request as check_request
from harvest_core.evaluation.request import check_run
from harvest_core.evaluation.request import plan_conditions as plan_conditions
from harvest_core.policies.bundle import PolicyBundle
from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.scenario import Scenario, scenario_sha256
from harvest_core.verify.certify import ShiftCertificate, certify_action_shift


def evaluate(
    scenario: Scenario,
    bundle: PolicyBundle,
    *,
    attacks: Sequence[str] = (),
    epsilons: Sequence[float] = (),
    episodes: int = 100,
    seed: int = 0,
    gate: dict[str, Any] | None = None,
    attack_settings: dict[str, dict[str, Any]] | None = None,
    radius: dict[str, Any] | None = None,
    progress: ProgressFn | None = None,
    should_cancel: Callable[[], bool] | None = None,
    reference: Callable[[Scenario], Any] | None = None,
    attack_epsilons: dict[str, Sequence[float]] | None = None,
    baseline: Baseline | None = None,
    certify_ect: bool = False,
    on_episodes: Callable[[EpisodeTable], None] | None = None,
) -> dict[str, Any]:
    """Evaluate a policy bundle on a scenario: the nominal condition, then every attack at every
    epsilon, each over `episodes` episodes; the SPEC §7 report.

    Same arguments and seed, same report, bit for bit.

    Args:
        scenario: the harvesting problem (harvest_core.sim.scenario.load_scenario).
        bundle: the policy file, read (harvest_core.policies.bundle.load_bundle); its sizes
            must fit the scenario's.
        attacks: attack names (harvest_core.attacks.ATTACKS), each at most once.
        epsilons: L-inf budgets, each at most once; needed as soon as an attack is named
            (unless every attack has its own in `attack_epsilons`). Each must mean something
            for its attack (SPEC §6b: delay counts whole steps, dropout a probability...).
        episodes: episodes per condition, 1 to MAX_EPISODES.
        seed: 0 to 2**63 - 1; every condition's generator is seeded from (seed, attack, epsilon).
        gate: thresholds (GateSpec's fields) for a pass/fail verdict in the report's `gate`.
        attack_settings: per attack name, that attack's settings (its settings model's fields).
        radius: a RadiusSpec as a dict: adds `robustness_radius`, the largest epsilon at which
            the gate (the request's, or the default one) still passes under radius["attack"].
        progress: called with the fraction done, 0 to 1.
        should_cancel: polled at every step; True stops the evaluation.
        reference: reference(scenario) -> harvest_core.planning.gap.BestKnown adds the
            report's `reference` block (SPEC §7); the caller decides how the best known plan
            is found (and cached).
        attack_epsilons: per attack name, its own epsilons instead of `epsilons` (a delay
            counts steps where uniform counts distance).
        baseline: an earlier report's Baseline (harvest_core.evaluation.baseline): adds the
            report's `baseline` block, champion against challenger, for the gate's
            max_relative_increase and max_worse_conditions. The request must be the
            baseline's (its seed, episodes, conditions and attack settings; baseline.request_of
            makes it).
        certify_ect: add SPEC §6c's certified worst-case ECT to every observation condition
            and the report's `certified_ect` block (harvest_core.evaluation.certified).

    Returns:
        The report as a JSON-able dict (harvest_wire.report.Report's fields).

    Raises:
        EvaluationError: a bad request (its `loc` names the field), a policy that does not fit
            the scenario or the attacks, or an attack that broke its budget.
        EvaluationCancelled: should_cancel() returned True.

    Example:
        >>> from harvest_core.evaluation.evaluate import evaluate
        >>> from harvest_core.policies.bundle import load_bundle
        >>> from harvest_core.sim.scenario import load_scenario
        >>> report = evaluate(
        ...     load_scenario("preset:paper-4-targets"),
        ...     load_bundle("policies/paper-4-targets.safetensors"),
        ...     attacks=["uniform"],
        ...     epsilons=[0.05],
        ...     episodes=4,
        ...     gate={"max_degradation": 0.5},
        ... )
        >>> [(c["attack"], c["epsilon"]) for c in report["conditions"]]
        [('none', 0.0), ('uniform', 0.05)]
        >>> report["conditions"][0]["degradation"], report["gate"]["passed"]
        (0.0, True)
    """
    check_run(episodes, seed)
    bundle.check_scenario(scenario)
    if baseline is not None:
        request_of(
            baseline,
            scenario_sha256(scenario),
            attacks=attacks,
            epsilons=epsilons,
            seed=seed,
            episodes=episodes,
            attack_settings=attack_settings,
        )
    request = check_request(
        attacks,
        epsilons,
        attack_settings,
        gate,
        bundle,
        radius,
        reference=reference is not None,
        baseline=baseline is not None,
        attack_epsilons=attack_epsilons,
        n_agents=scenario.n_agents,
        certify_ect=certify_ect,
    )
    network = policy_network(bundle)
    cancelled = should_cancel or (lambda: False)
    report_progress = progress or (lambda fraction: None)
    # Progress units: one per condition, and one per bisection probe of the radius.
    units = len(request.conditions) + (expected_probes(request.radius) if request.radius is not None else 0)
    share = _progress_shares(report_progress, units)
    certificates = Certificates(network, scenario.rho_max)

    conditions: list[Condition] = []
    for index, spec in enumerate(request.conditions):
        condition, states = run_condition(
            scenario,
            network,
            spec,
            request.settings[spec.attack],
            episodes,
            seed,
            share(index),
            cancelled,
            nominal=conditions[0] if conditions else None,
            certify=certificates.at if certificates.ready else None,
            on_episodes=on_episodes,
        )
        if spec.is_nominal:
            certificates.over(states)
        conditions.append(condition)

    report = Report(
        scenario_sha256=scenario_sha256(scenario),
        policy_sha256=bundle.sha256,
        seed=seed,
        episodes=episodes,
        version=__version__,
        termination=scenario.termination,
        conditions=conditions,
    )
    if network.manifest.action_head == "lattice" and certificates.states is not None and len(certificates.states):
        from harvest_core.verify.argmax import certified_argmax_margin

        report.certified_argmax_margin = float(certified_argmax_margin(network, certificates.states).min())
    if certify_ect:
        from harvest_core.evaluation.certified import certify_report

        report.certified_ect = certify_report(scenario, network, request.settings, conditions)
    add_verdicts(report, scenario, request.gate, reference, baseline)
    if request.radius is not None:
        spec, probe_settings = request.radius, request.settings[request.radius.attack]
        probe_units = itertools.count(len(request.conditions))

        def run_at(eps: float) -> Condition:
            return run_condition(
                scenario,
                network,
                ConditionSpec(spec.attack, eps),
                probe_settings,
                episodes,
                seed,
                share(min(next(probe_units), units - 1)),
                cancelled,
                nominal=conditions[0],
                certify=certificates.at,
            )[0]

        gate_spec = request.gate if request.gate is not None else parse_gate({"preset": "default"})
        # A probe's epsilon is in no baseline: the radius is the gate's absolute thresholds.
        gate_spec = gate_spec.model_copy(update={"max_relative_increase": None, "max_worse_conditions": None})
        report.robustness_radius = search_radius(
            spec, gate_spec, conditions[0], report.reference, run_at, certificates.bound_at
        )
    result = report.model_dump(mode="json")
    where = first_non_finite(result)
    if where is not None:
        # The bundle's values are bounded at upload (harvest_core.policies.bundle), so this is an
        # evaluation whose arithmetic still overflowed: no report is better than a wrong one.
        raise EvaluationError(
            f"the evaluation produced a non-finite number at {where}: the policy's outputs overflow under this "
            "request (no report written)"
        )
    report_progress(1.0)
    return result


def condition_seed(seed: int, attack: str, epsilon: float) -> int:
    """A 63-bit seed per condition, stable across processes and machines."""
    digest = hashlib.sha256(f"{seed}|{attack}|{float(epsilon)!r}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def policy_network(bundle: PolicyBundle) -> PolicyNetwork:
    """The bundle's network, frozen, in the precision its actor's weights were stored in
    (float32 bundles are the norm); the simulator is float64 whatever the policy."""
    stored_f64 = any(code == "F64" for name, code in bundle.dtypes.items() if name.startswith("actor."))
    network = PolicyNetwork.from_bundle(bundle, dtype=torch.float64 if stored_f64 else torch.float32)
    network.requires_grad_(False)
    return network


class Certificates:
    """The certified action-shift bounds (SPEC §6) over the nominal trajectory's states, one per
    epsilon, shared by every attack at that epsilon and by the radius's probes: a certificate
    depends on epsilon and those states alone."""

    def __init__(self, network: PolicyNetwork, rho_max: float) -> None:
        self.network, self.rho_max = network, rho_max
        self.states: Tensor | None = None
        self.made: dict[float, ShiftCertificate] = {}

    @property
    def ready(self) -> bool:
        """Whether the nominal condition has run (its states are known)."""
        return self.states is not None

    def over(self, states: Tensor) -> None:
        """The nominal trajectory's decision states, (N, 2M + T)."""
        self.states = states

    def at(self, epsilon: float) -> ShiftCertificate:
        if self.states is None:
            raise RuntimeError("certificates are taken over the nominal states: run the nominal condition first")
        if epsilon not in self.made:
            self.made[epsilon] = certify_action_shift(self.network, self.states, epsilon, self.rho_max)
        return self.made[epsilon]

    def bound_at(self, epsilon: float) -> float:
        """The largest certified per-agent action shift at epsilon."""
        return float(self.at(epsilon).bound.max())


def run_condition(
    scenario: Scenario,
    network: PolicyNetwork,
    spec: ConditionSpec,
    parsed: BaseModel,
    episodes: int,
    seed: int,
    progress: ProgressFn,
    should_cancel: Callable[[], bool],
    *,
    nominal: Condition | None,
    certify: Callable[[float], ShiftCertificate] | None = None,
    on_episodes: Callable[[EpisodeTable], None] | None = None,
) -> tuple[Condition, Tensor]:
    """One condition, scored against `nominal` (None: this is the nominal condition); also the
    true observations episode 0 acted on (its decision states), which for the nominal condition
    are the states the certificates are taken over.

    Five steps, one function each: build the attack, disrupt the episodes' rows (SPEC §6b;
    nothing for an observation attack), act (perturb, check, run the policy), roll the episodes
    out keeping episode 0's path, and score them into a `Condition`."""
    attack = get_attack(spec.attack)
    generator = torch.Generator().manual_seed(condition_seed(seed, spec.attack, spec.epsilon))
    prep_share = 0.5 if attack.prepares else 0.0
    perturbation, env = build_perturbation(
        scenario, network, spec, parsed, episodes, generator, lambda f: progress(prep_share * f), should_cancel
    )
    disruption = disruption_of(perturbation)
    fixed_rows = disruption.rows()  # a disruption's own episodes (failure: one per agent), reported as such
    shift = ShiftMeter()
    act = acting(network, spec, perturbation, generator, env.rho_max, shift, should_cancel)
    start = disruption.disrupt(env, env.initial_state(), generator)
    state, sample = roll_out(
        env, act, lambda f: progress(prep_share + (1 - prep_share) * f), start, generator, kept=fixed_rows or 1
    )
    outcome = env.outcome(state)
    worst_case = disruption.worst_case(outcome)
    if fixed_rows is not None:
        episodes = fixed_rows
        if worst_case is not None and worst_case.get("agent", 0) != 0:
            row = int(worst_case["agent"])
            worst_case["trajectory"] = sample.trajectory(row, int(outcome.steps[row]))
    elif not attack.stochastic:  # every episode is the one simulated
        outcome = type(outcome)(*(t.expand(episodes, *t.shape[1:]) for t in outcome))
    # SPEC §6: over the nominal trajectory's states, at this condition's epsilon.
    observed = attack.target == "observation"  # a disruption's epsilon is no ball to certify over
    certificate = certify(spec.epsilon) if not spec.is_nominal and observed and certify is not None else None
    stats_rng = np.random.default_rng(condition_seed(seed, spec.attack + "/stats", spec.epsilon))
    condition = score(
        spec,
        parsed,
        episodes,
        outcome,
        stats_rng,
        shift,
        certificate,
        perturbation.diagnostics(),
        sample.trajectory(0, int(outcome.steps[0])),
        None if nominal is None else nominal.ect.mean,
        worst_case,
    )
    if on_episodes is not None:
        on_episodes(EpisodeTable.of(spec.attack, spec.epsilon, outcome))
    return condition, sample.decision_states(network.manifest.obs_dim)


def add_verdicts(
    report: Report,
    scenario: Scenario,
    gate: GateSpec | None,
    reference: Callable[[Scenario], Any] | None,
    baseline: Baseline | None = None,
) -> None:
    """What needs every condition, in this order: the reference block (when `reference` is
    given), the baseline block (when `baseline` is), then the gate's verdict on the conditions
    and those blocks. `evaluate` and a sweep's assembly (harvest_core.evaluation.sweep) both
    finish a report with it."""
    if reference is not None:
        from harvest_core.planning.gap import reference_block

        nominal = report.conditions[0]
        report.reference = Reference(**reference_block(scenario, nominal.ect.mean, reference(scenario)))
    if baseline is not None:
        report.baseline = compare(report.conditions, baseline)
    if gate is not None:
        report.gate = judge(report.conditions, gate, report.reference, report.baseline)


def _progress_shares(report: ProgressFn, units: int) -> Callable[[int], ProgressFn]:
    """share(unit)(fraction) reports unit `unit` of `units` done to `fraction` (clamped to 0..1)."""

    def share(unit: int) -> ProgressFn:
        def progress(fraction: float) -> None:
            report(min(1.0, (unit + min(max(fraction, 0.0), 1.0)) / units))

        return progress

    return share
