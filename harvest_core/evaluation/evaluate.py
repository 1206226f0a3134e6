"""`evaluate`: the single entry point the CLI and the workers call (SPEC §6-7).

For each condition (attack, epsilon) it rolls out every episode at once with the deterministic
mean action on the perturbed observation, checks the attack's budget at every step, and
scores the episodes with the exact ECT accounting. Each condition draws from its own
generator, seeded from (seed, attack, epsilon), so a condition's numbers do not depend on
which other conditions were asked for.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ValidationError
from torch import Tensor

from harvest_core import __version__
from harvest_core.allocation import buffers_kept
from harvest_core.attacks import get_attack
from harvest_core.errors import (
    EvaluationError,
    errors_at,
    invalid,
    settings_object,
)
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
from harvest_core.evaluation.gate import GateSpec, parse_gate
from harvest_core.evaluation.radius import RadiusResult, RadiusSpec, bisect, expected_probes
from harvest_core.evaluation.report import MAX_SEED, Condition, Reference, Report
from harvest_core.policies.bundle import PolicyBundle
from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.scenario import Scenario, scenario_sha256
from harvest_core.verify.certify import ShiftCertificate, certify_action_shift

MAX_EPISODES = 1_000_000


def condition_seed(seed: int, attack: str, epsilon: float) -> int:
    """A 63-bit seed per condition, stable across processes and machines."""
    digest = hashlib.sha256(f"{seed}|{attack}|{float(epsilon)!r}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def first_duplicate(values: Sequence[object]) -> int | None:
    """The index of the first value equal to an earlier one (-0.0 equals 0.0), or None."""
    seen: set[object] = set()
    for i, value in enumerate(values):
        if value in seen:
            return i
        seen.add(value)
    return None


def plan_conditions(attacks: Sequence[str], epsilons: Sequence[float]) -> list[ConditionSpec]:
    """Nominal first, then every attack at every epsilon (SPEC §7). A repeated attack or
    epsilon is refused: merging it silently would report fewer conditions than were asked.
    Errors carry the path of the bad item: ("attacks", 1), ("epsilons", 0), ("epsilons",)."""
    for i, eps in enumerate(epsilons):
        if not (isinstance(eps, int | float) and not isinstance(eps, bool) and math.isfinite(eps) and eps >= 0):
            raise EvaluationError(
                f"epsilons[{i}]: epsilon must be a finite number >= 0, got {eps!r}", loc=("epsilons", i)
            )
    for i, name in enumerate(attacks):
        if name != "none":
            with errors_at("attacks", i):
                get_attack(name)
    for field, values in (("attacks", attacks), ("epsilons", epsilons)):
        if (i := first_duplicate(values)) is not None:
            raise EvaluationError(f"{field}[{i}]: {values[i]!r} is given twice", loc=(field, i), type="duplicate")
    real_attacks = [a for a in attacks if a != "none"]
    if real_attacks and not epsilons:
        raise EvaluationError("attacks need at least one epsilon (e.g. --epsilon 0.05)", loc=("epsilons",))
    if epsilons and not real_attacks:
        # Silently running the nominal condition alone would pass for a robustness test.
        raise EvaluationError(
            "epsilons given but no attack to run them with (e.g. --attack uniform)", loc=("epsilons",)
        )
    plan = [ConditionSpec("none", 0.0)]
    # + 0.0: -0.0 is the same budget as 0.0 and must be reported (and seeded) as 0.0.
    plan += [ConditionSpec(a, float(e) + 0.0) for a in real_attacks for e in epsilons]
    return plan


@dataclass(frozen=True)
class CheckedRequest:
    """An evaluation request whose every part has been validated, before anything runs."""

    conditions: list[ConditionSpec]
    settings: dict[str, BaseModel]  # attack name -> its parsed settings
    gate: GateSpec | None
    radius: RadiusSpec | None = None

    def check_policy(self, bundle: PolicyBundle) -> None:
        """What the request asks of the policy itself: a critic for attacks that use one,
        log_std for divergence "kl". EvaluationError (about the policy: no `loc`)."""
        for name, settings in self.settings.items():
            if get_attack(name).needs_critic and not any(t.startswith("critic.") for t in bundle.tensors):
                from harvest_core.attacks.critic import NO_CRITIC

                raise EvaluationError(NO_CRITIC)
            # KL needs the Gaussians' spread, which only a bundle with log_std has.
            if getattr(settings, "divergence", None) == "kl" and "log_std" not in bundle.tensors:
                raise EvaluationError(
                    f"attack {name!r}: divergence 'kl' needs a policy with log_std; this bundle has none (use "
                    "'displacement')"
                )


def check_request(
    attacks: Sequence[str],
    epsilons: Sequence[float],
    attack_settings: dict[str, dict[str, Any]] | None = None,
    gate: dict[str, Any] | None = None,
    bundle: PolicyBundle | None = None,
    radius: dict[str, Any] | None = None,
    reference: bool | None = None,
    baseline: bool | None = None,
) -> CheckedRequest:
    """Validate attacks, epsilons, per-attack settings, radius and gate in one pass (and,
    given the bundle, what they need of it; given `reference`, whether the report will have
    the reference block the gate may need). Every model is strict (JSON types as given).
    EvaluationError names the first problem; its `loc` is that field's path in the request,
    e.g. ("gate", "max_ect"). The service calls this at submission, so a bad request is a
    4xx naming the field, not a failed job. `baseline`, like `reference`: whether the report
    will have the baseline block the gate's relative thresholds need."""
    plan = plan_conditions(attacks, epsilons)
    with errors_at("radius"):
        radius_spec = _parse_radius(radius)
    given = attack_settings or {}
    if not isinstance(given, dict):
        raise EvaluationError(
            "attack_settings must map attack names to objects", loc=("attack_settings",), type="dict_type"
        )
    names = [c.attack for c in plan] + ([radius_spec.attack] if radius_spec is not None else [])
    unknown = sorted(set(given) - set(names), key=list(given).index)
    if unknown:
        raise EvaluationError(
            f"settings given for attacks not evaluated: {', '.join(unknown)}", loc=("attack_settings", unknown[0])
        )
    parsed: dict[str, BaseModel] = {}
    for name in dict.fromkeys(names):
        with errors_at("attack_settings", name):
            try:
                parsed[name] = get_attack(name).settings_model.model_validate(given.get(name, {}))
            except ValidationError as exc:
                error = invalid(exc, EvaluationError, f"settings of attack {name!r}", "settings")
                if error.type == "extra_forbidden":  # a typo: say what is spelt right
                    known = ", ".join(get_attack(name).settings_model.model_fields) or "none"
                    error = EvaluationError(f"{error} (known fields: {known})", loc=error.loc, type=error.type)
                raise error from None
    gate_spec = None
    if gate is not None:
        with errors_at("gate"):
            gate_spec = parse_gate(gate)
        if gate_spec.max_optimality_gap is not None and reference is False:
            raise EvaluationError(
                'gate.max_optimality_gap needs the report\'s reference: ask for one ("reference": true in the '
                "API, --reference on the CLI)",
                loc=("gate", "max_optimality_gap"),
            )
        for field in ("max_relative_increase", "max_worse_conditions"):
            if getattr(gate_spec, field) is not None and baseline is False:
                raise EvaluationError(
                    f"gate.{field} is relative to a baseline: give one (--baseline REPORT.json on the CLI, "
                    '"baseline": EVALUATION_ID in the API)',
                    loc=("gate", field),
                )
    checked = CheckedRequest(plan, parsed, gate_spec, radius_spec)
    if bundle is not None:
        checked.check_policy(bundle)
    return checked


def _parse_radius(radius: Any) -> RadiusSpec | None:
    if radius is None:
        return None
    spec = settings_object(radius, RadiusSpec, "radius", 'such as {"attack": "pgd"}')
    if spec.attack == "none":
        raise EvaluationError("radius: attack 'none' has no radius; name a real attack (e.g. pgd)", loc=("attack",))
    with errors_at("attack"):
        get_attack(spec.attack)
    if spec.tolerance >= spec.max_epsilon:
        raise EvaluationError(
            f"radius: tolerance {spec.tolerance:g} must be below max_epsilon {spec.max_epsilon:g}", loc=("tolerance",)
        )
    return spec


def _run_condition(
    scenario: Scenario,
    network: PolicyNetwork,
    spec: ConditionSpec,
    parsed: BaseModel,
    episodes: int,
    seed: int,
    progress: ProgressFn,
    should_cancel: Callable[[], bool],
    certify: Callable[[float], ShiftCertificate] | None = None,
) -> tuple[Condition, Tensor]:
    """One condition; also the true observations episode 0 acted on (its decision states),
    which for the nominal condition are the states the certificates are taken over.

    Four steps, one function each: build the attack, act (perturb, check, run the policy),
    roll the episodes out keeping episode 0's path, and score them into a `Condition`."""
    attack = get_attack(spec.attack)
    generator = torch.Generator().manual_seed(condition_seed(seed, spec.attack, spec.epsilon))
    prep_share = 0.5 if attack.prepares else 0.0
    perturbation, env = build_perturbation(
        scenario, network, spec, parsed, episodes, generator, lambda f: progress(prep_share * f), should_cancel
    )
    shift = ShiftMeter()
    act = acting(network, spec, perturbation, generator, env.rho_max, shift, should_cancel)
    state, sample = roll_out(env, act, lambda f: progress(prep_share + (1 - prep_share) * f))
    outcome = env.outcome(state)
    if not attack.stochastic:  # every episode is the one simulated
        outcome = type(outcome)(*(t.expand(episodes, *t.shape[1:]) for t in outcome))
    certificate = None
    if spec.attack != "none" and certify is not None:
        # SPEC §6: over the nominal trajectory's states, at this condition's epsilon.
        certificate = certify(spec.epsilon)
    stats_rng = np.random.default_rng(condition_seed(seed, spec.attack + "/stats", spec.epsilon))
    condition = score(
        spec, parsed, episodes, outcome, stats_rng, shift, certificate, perturbation.diagnostics(), sample.trajectory
    )
    return condition, sample.decision_states(network.manifest.obs_dim)


def _radius(
    scenario: Scenario,
    network: PolicyNetwork,
    request: CheckedRequest,
    episodes: int,
    seed: int,
    nominal: Condition,
    certify: Callable[[float], ShiftCertificate],
    progress: Callable[[int, float], None],
    should_cancel: Callable[[], bool],
    reference: Reference | None,
) -> RadiusResult:
    """Bisect epsilon for the gate under request.radius.attack, then for the certificate.
    `reference`: the report's, which the gate's max_optimality_gap judges the nominal on."""
    from harvest_core.evaluation.gate import apply_gate

    spec = request.radius
    assert spec is not None
    gate = request.gate if request.gate is not None else parse_gate({"preset": "default"})
    # A probe's epsilon is in no baseline: the radius is the gate's absolute thresholds only.
    gate = gate.model_copy(update={"max_relative_increase": None, "max_worse_conditions": None})
    settings = request.settings[spec.attack]
    done = 0

    def report_of(conditions: list[Condition]) -> Report:
        return Report(
            scenario_sha256="",
            policy_sha256="",
            seed=seed,
            episodes=episodes,
            version=__version__,
            termination=scenario.termination,
            conditions=conditions,
            reference=reference,
        )

    def gate_passes(eps: float) -> tuple[bool, float | None]:
        nonlocal done
        condition, _ = _run_condition(
            scenario,
            network,
            ConditionSpec(spec.attack, eps),
            settings,
            episodes,
            seed,
            lambda f: progress(done, f),
            should_cancel,
            certify,
        )
        done += 1
        condition.degradation = condition.ect.mean / nominal.ect.mean - 1.0 if nominal.ect.mean > 0 else 0.0
        return apply_gate(report_of([nominal, condition]), gate).passed, None

    nominal_ok = apply_gate(report_of([nominal]), gate).passed
    radius, bracket, probes = bisect(gate_passes, spec, nominal_ok)
    max_shift = spec.max_shift if spec.max_shift is not None else gate.max_certified_action_shift
    certified = None
    if max_shift is not None:

        def proved(eps: float) -> tuple[bool, float | None]:
            bound = float(certify(eps).bound.max())
            return bound <= max_shift, bound

        certified = bisect(proved, spec)
    return RadiusResult(
        attack=spec.attack,
        tolerance=spec.tolerance,
        max_epsilon=spec.max_epsilon,
        robustness_radius=radius,
        bracket=bracket,
        probes=probes,
        certified_max_shift=max_shift,
        certified_radius=None if certified is None else certified[0],
        certified_bracket=None if certified is None else certified[1],
        certified_probes=[] if certified is None else certified[2],
    )


# Freed buffers reused from step to step instead of faulted back in (harvest_core.allocation).
@buffers_kept()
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
    baseline: Baseline | None = None,
) -> dict[str, Any]:
    """Evaluate a policy bundle on a scenario; returns the SPEC §7 report as a JSON-able dict.

    attack_settings maps an attack name to its settings (see each attack's settings model).
    radius (a RadiusSpec as a dict) adds `robustness_radius`: bisection on epsilon for the
    largest one at which the gate (the request's, or the default one) still passes.
    progress(fraction) is called with 0..1; should_cancel() is polled every step.
    reference(scenario) -> planning.gap.BestKnown adds the report's `reference` block (SPEC
    v2 §7); the caller decides how the best known plan is found (and cached).
    baseline (harvest_core.evaluation.baseline) adds the report's `baseline` block, champion
    against challenger; the request must be the baseline's (its seed, episodes, conditions and
    attack settings: baseline.request_of makes it), or EvaluationError.
    """
    if not 1 <= episodes <= MAX_EPISODES:
        raise EvaluationError(f"episodes must be between 1 and {MAX_EPISODES}, got {episodes}")
    if not 0 <= seed <= MAX_SEED:
        raise EvaluationError(f"seed must be an integer from 0 to 2^63 - 1, got {seed}")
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
    )
    plan = request.conditions
    # The network runs in the precision its weights were stored in (float32 bundles are the
    # norm); the simulator is float64 whatever the policy.
    stored_f64 = any(code == "F64" for name, code in bundle.dtypes.items() if name.startswith("actor."))
    network = PolicyNetwork.from_bundle(bundle, dtype=torch.float64 if stored_f64 else torch.float32)
    network.requires_grad_(False)
    report_progress = progress or (lambda fraction: None)
    cancelled = should_cancel or (lambda: False)

    conditions: list[Condition] = []
    nominal_states: Tensor | None = None
    certificates: dict[float, ShiftCertificate] = {}

    def certify(eps: float) -> ShiftCertificate:
        # The certificate depends on epsilon and the nominal states only: one per epsilon,
        # shared by every attack at that epsilon (and by the radius probes).
        assert nominal_states is not None
        if eps not in certificates:
            certificates[eps] = certify_action_shift(network, nominal_states, eps, scenario.rho_max)
        return certificates[eps]

    # Progress units: one per condition, and one per bisection probe of the radius.
    units = len(plan) + (expected_probes(request.radius) if request.radius is not None else 0)
    for index, spec in enumerate(plan):

        def condition_progress(fraction: float, index: int = index) -> None:
            report_progress((index + min(max(fraction, 0.0), 1.0)) / units)

        condition, states = _run_condition(
            scenario,
            network,
            spec,
            request.settings[spec.attack],
            episodes,
            seed,
            condition_progress,
            cancelled,
            certify if nominal_states is not None else None,
        )
        if spec.attack == "none":
            nominal_states = states
        conditions.append(condition)
    nominal = conditions[0].ect.mean
    for condition in conditions:
        condition.degradation = condition.ect.mean / nominal - 1.0 if nominal > 0 else 0.0

    report = Report(
        scenario_sha256=scenario_sha256(scenario),
        policy_sha256=bundle.sha256,
        seed=seed,
        episodes=episodes,
        version=__version__,
        termination=scenario.termination,
        conditions=conditions,
    )
    if reference is not None:
        from harvest_core.planning.gap import reference_block

        report.reference = Reference(**reference_block(scenario, nominal, reference(scenario)))
    if baseline is not None:
        report.baseline = compare(conditions, baseline)
    if request.gate is not None:
        from harvest_core.evaluation.gate import apply_gate

        report.gate = apply_gate(report, request.gate)
    if request.radius is not None:
        assert nominal_states is not None

        def probe_progress(done: int, fraction: float) -> None:
            report_progress(min(1.0, (len(plan) + done + min(max(fraction, 0.0), 1.0)) / units))

        report.robustness_radius = _radius(
            scenario,
            network,
            request,
            episodes,
            seed,
            conditions[0],
            certify,
            probe_progress,
            cancelled,
            report.reference,
        )
    report_progress(1.0)
    return report.model_dump(mode="json")
