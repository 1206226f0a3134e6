"""An evaluation request checked before anything runs: the conditions it plans (nominal first,
then every attack at every epsilon), each attack's settings, the gate and the radius, and the
run's own limits (episodes, seed). The CLI, the service and `evaluate` call the same checks, so
a bad request is refused alike everywhere, naming the field."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ValidationError

from harvest_core.attacks import get_attack
from harvest_core.errors import EvaluationError, errors_at, invalid, settings_object
from harvest_core.evaluation.condition import ConditionSpec
from harvest_core.evaluation.gate import GateSpec, parse_gate
from harvest_core.evaluation.radius import RadiusSpec
from harvest_core.evaluation.report import MAX_SEED, NOMINAL
from harvest_core.policies.bundle import PolicyBundle
from harvest_wire.scenario import json_integers

MAX_EPISODES = 1_000_000


def check_run(episodes: int, seed: int) -> None:
    """The run's own limits: 1..MAX_EPISODES episodes, a seed of 0..MAX_SEED; EvaluationError
    naming the field."""
    if not 1 <= episodes <= MAX_EPISODES:
        raise EvaluationError(f"episodes must be between 1 and {MAX_EPISODES}, got {episodes}", loc=("episodes",))
    if not 0 <= seed <= MAX_SEED:
        raise EvaluationError(f"seed must be an integer from 0 to 2^63 - 1, got {seed}", loc=("seed",))


def first_duplicate(values: Sequence[object]) -> int | None:
    """The index of the first value equal to an earlier one (-0.0 equals 0.0), or None."""
    seen: set[object] = set()
    for i, value in enumerate(values):
        if value in seen:
            return i
        seen.add(value)
    return None


def _check_epsilons(values: Sequence[float], loc: tuple[str, ...]) -> None:
    where = ".".join(loc)
    if not isinstance(values, list | tuple):
        raise EvaluationError(f"{where} must be a list of numbers", loc=loc, type="list_type")
    for i, eps in enumerate(values):
        if not (isinstance(eps, int | float) and not isinstance(eps, bool) and math.isfinite(eps) and eps >= 0):
            raise EvaluationError(f"{where}[{i}]: epsilon must be a finite number >= 0, got {eps!r}", loc=(*loc, i))
    if (i := first_duplicate(values)) is not None:
        raise EvaluationError(f"{where}[{i}]: {values[i]!r} is given twice", loc=(*loc, i), type="duplicate")


def plan_conditions(
    attacks: Sequence[str], epsilons: Sequence[float], attack_epsilons: dict[str, Sequence[float]] | None = None
) -> list[ConditionSpec]:
    """Nominal first, then every attack at every epsilon (SPEC §7): `epsilons`, or the
    attack's own list in `attack_epsilons` (a delay counts steps where uniform counts
    distance, so one list rarely fits both). Each epsilon must mean something for its attack
    (SPEC §6b: delay 1.5 does not). A repeated attack or epsilon is refused: merging it
    silently would report fewer conditions than were asked. Errors carry the path of the bad
    item: ("attacks", 1), ("epsilons", 0), ("epsilons",), ("attack_epsilons", "delay", 0)."""
    _check_epsilons(epsilons, ("epsilons",))
    for i, name in enumerate(attacks):
        if name != NOMINAL:
            with errors_at("attacks", i):
                get_attack(name)
    if (i := first_duplicate(attacks)) is not None:
        raise EvaluationError(f"attacks[{i}]: {attacks[i]!r} is given twice", loc=("attacks", i), type="duplicate")
    own = attack_epsilons or {}
    if not isinstance(own, dict):
        raise EvaluationError("attack_epsilons must map attack names to lists of epsilons", loc=("attack_epsilons",))
    for name, values in own.items():
        if name not in attacks or name == NOMINAL:
            raise EvaluationError(
                f"attack_epsilons.{name}: {name!r} is not among the attacks evaluated", loc=("attack_epsilons", name)
            )
        _check_epsilons(values, ("attack_epsilons", name))
    real_attacks = [a for a in attacks if a != NOMINAL]
    if any(not own.get(a, epsilons) for a in real_attacks):
        raise EvaluationError("attacks need at least one epsilon (e.g. --epsilon 0.05)", loc=("epsilons",))
    if epsilons and not [a for a in real_attacks if a not in own]:
        # Silently running the nominal condition alone would pass for a robustness test.
        raise EvaluationError(
            "epsilons given but no attack to run them with (e.g. --attack uniform)", loc=("epsilons",)
        )
    plan = [ConditionSpec(NOMINAL, 0.0)]
    for a in real_attacks:
        values, loc = (own[a], ("attack_epsilons", a)) if a in own else (epsilons, ("epsilons",))
        check = get_attack(a).check_epsilon
        for i, e in enumerate(values):
            if (why := check(float(e))) is not None:
                where = ".".join(loc)
                meaning = get_attack(a).epsilon_means
                raise EvaluationError(
                    f"{where}[{i}]: epsilon {e!r} of attack {a!r} {why} (its epsilon is the {meaning})",
                    loc=(*loc, i),
                )
        # + 0.0: -0.0 is the same budget as 0.0 and must be reported (and seeded) as 0.0.
        plan += [ConditionSpec(a, float(e) + 0.0) for e in values]
    return plan


@dataclass(frozen=True)
class CheckedRequest:
    """An evaluation request whose every part has been validated, before anything runs."""

    conditions: list[ConditionSpec]
    settings: dict[str, BaseModel]  # attack name -> its parsed settings
    gate: GateSpec | None
    radius: RadiusSpec | None = None

    def check_policy(self, bundle: PolicyBundle) -> None:
        """What the request's attacks need of the policy itself (each attack's check_bundle:
        critic tensors, log_std for divergence "kl"). EvaluationError (about the policy: no
        `loc`)."""
        for name, settings in self.settings.items():
            get_attack(name).check_bundle(bundle, settings)


def check_request(
    attacks: Sequence[str],
    epsilons: Sequence[float],
    attack_settings: dict[str, dict[str, Any]] | None = None,
    gate: dict[str, Any] | None = None,
    bundle: PolicyBundle | None = None,
    radius: dict[str, Any] | None = None,
    reference: bool | None = None,
    baseline: bool | None = None,
    attack_epsilons: dict[str, Sequence[float]] | None = None,
    n_agents: int | None = None,
    certify_ect: bool | None = None,
) -> CheckedRequest:
    """Validate attacks, epsilons, per-attack settings, radius and gate in one pass (and,
    given the bundle, what they need of it; given `reference`, whether the report will have
    the reference block the gate may need). Every model is strict (JSON types as given).
    EvaluationError names the first problem; its `loc` is that field's path in the request,
    e.g. ("gate", "max_ect"). The service calls this at submission, so a bad request is a
    4xx naming the field, not a failed job. `n_agents` (else the bundle's) bounds `agent:J`
    in an attack's `components`; `attack_epsilons` gives attacks their own epsilons; given
    `certify_ect`, whether the report will have the certified ECT the gate may need. `baseline`,
    like `reference`: whether the report will have the baseline block the gate's relative
    thresholds need."""
    plan = plan_conditions(attacks, epsilons, attack_epsilons)
    agents = n_agents if n_agents is not None else (bundle.manifest.n_agents if bundle is not None else None)
    _check_failure(attacks, agents)
    with errors_at("radius"):
        radius_spec = parse_radius(radius)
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
            _check_components(name, given.get(name, {}), agents)
            try:
                model = get_attack(name).settings_model
                parsed[name] = model.model_validate(json_integers(given.get(name, {}), model))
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
        if gate_spec.max_certified_ect is not None and certify_ect is False:
            raise EvaluationError(
                'gate.max_certified_ect needs the certified ECT: ask for it ("certify_ect": true in the API, '
                "--certify-ect on the CLI)",
                loc=("gate", "max_certified_ect"),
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


def _check_failure(attacks: Sequence[str], n_agents: int | None) -> None:
    if n_agents == 1 and "failure" in attacks:
        raise EvaluationError(
            "attacks: failure needs at least two agents: with one, the drone lost leaves no one to finish the mission",
            loc=("attacks", list(attacks).index("failure")),
        )


def check_agents(attacks: Sequence[str], attack_settings: dict[str, Any] | None, n_agents: int) -> None:
    """What the request asks of the scenario's agents, once they are known (the service resolves
    the scenario after checking the request): `failure` needs two, and every attack's
    `components` agent:J an agent J < M. EvaluationError naming the field."""
    _check_failure(attacks, n_agents)
    for name, settings in (attack_settings or {}).items():
        with errors_at("attack_settings", name):
            _check_components(name, settings, n_agents)


def _check_components(name: str, settings: Any, n_agents: int | None) -> None:
    """SPEC §6 `components`: only on an observation attack, and agent:J only for J < M."""
    if not isinstance(settings, dict) or "components" not in settings:
        return
    attack = get_attack(name)
    if not attack.has_components:
        raise EvaluationError(
            f"attack_settings.{name}.components: attack {name!r} has no components (it disrupts the {attack.target}, "
            "not the observation); components apply to uniform, learned, pgd, optimal and critic",
            loc=("components",),
        )
    value = settings["components"]
    named = isinstance(value, str) and value.startswith("agent:") and value[6:].isdigit()
    if n_agents is not None and named and int(value[6:]) >= n_agents:
        raise EvaluationError(
            f"attack_settings.{name}.components: {value!r} names no agent: this policy flies {n_agents} "
            f"(agent:0 to agent:{n_agents - 1})",
            loc=("components",),
        )


def parse_radius(radius: Any) -> RadiusSpec | None:
    """Validate a radius search given as a dict (None: none asked for); EvaluationError with the
    field's `loc` within it."""
    if radius is None:
        return None
    spec = settings_object(radius, RadiusSpec, "radius", 'such as {"attack": "pgd"}')
    if spec.attack == NOMINAL:
        raise EvaluationError("radius: attack 'none' has no radius; name a real attack (e.g. pgd)", loc=("attack",))
    with errors_at("attack"):
        attack = get_attack(spec.attack)
    if spec.attack == "delay" and spec.max_epsilon < 1:
        raise EvaluationError(
            f"radius: for delay, max_epsilon is the longest delay tried in whole steps (at least 1), got "
            f"{spec.max_epsilon:g}",
            loc=("max_epsilon",),
        )
    if spec.attack not in ("delay", "failure") and (why := attack.check_epsilon(spec.max_epsilon)) is not None:
        raise EvaluationError(
            f"radius: max_epsilon {spec.max_epsilon:g} of attack {spec.attack!r} {why} (its epsilon is the "
            f"{attack.epsilon_means})",
            loc=("max_epsilon",),
        )
    # A tolerance >= max_epsilon is kept: [0, max_epsilon] is then already narrow enough, so the
    # search is its one probe at max_epsilon (radius max_epsilon if it passes, else 0).
    return spec
