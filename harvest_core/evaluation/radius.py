"""Robustness radius: the largest epsilon at which the gate still passes under one attack,
found by bisection, and the certified radius: the largest epsilon at which the certificate
alone (SPEC §6) proves the action shift stays under a bound.

Empirical radius. With G(eps) = "the gate passes on the nominal condition and on
(attack, eps)", bisection keeps an interval [lo, hi] with G(lo) true and G(hi) false,
starting from [0, max_epsilon], and halves it until hi - lo <= tolerance; the radius is lo.
A tolerance >= max_epsilon makes the search its first probe alone: max_epsilon, or 0.
If G(max_epsilon) holds the radius is max_epsilon and the bracket is open above (hi null).
Bisection finds *a* boundary point: if G is not monotone in eps (an attack may be luckier at
a larger budget), a smaller eps outside the bracket may still fail; the evaluations it made
are all listed, so nothing is hidden.

Disruptions (SPEC §6b) whose epsilon counts whole things are searched on whole numbers:
- `delay`: bisection on k in 1..floor(max_epsilon) steps; the radius is the largest delay at
  which the gate passes (0: one step late already fails);
- `failure`: bisection on the stop step s in 1..N0 (N0 the nominal episode's steps; losing a
  drone later hurts less), epsilon s / N0; the radius is the earliest fraction of the mission
  at which a drone can be lost with the gate passing, and the bracket's failed end is the
  earliest failing fraction's boundary: the latest loss that still fails the gate. A radius of 1
  with a failed end of ~1 means even a loss at the last step fails.
Their tolerance is one step (1, or 1 / N0). No certified radius there: a disruption moves no
observation within a ball.

Certified radius. The certified bound B(eps) is non-decreasing in eps for IBP (a larger box
contains the smaller one); the reported bound is the minimum of IBP and the linear bounds,
which in practice grows with eps too. The same bisection on B(eps) <= max_shift gives the
certified radius: below it, no perturbation of that size can move any agent's action by
more than max_shift on the nominal trajectory, whatever the attack.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from harvest_core.attacks import get_attack
from harvest_core.attacks.failure import stop_step
from harvest_core.evaluation.gate import GateSpec, judge
from harvest_core.evaluation.report import Condition, Reference
from harvest_wire.report import RadiusProbe as RadiusProbe
from harvest_wire.report import RadiusResult as RadiusResult
from harvest_wire.specs import RadiusSpec as RadiusSpec


def expected_probes(spec: RadiusSpec) -> int:
    """Probes of one bisection: max_epsilon, then halvings down to the tolerance (for a search
    on whole steps, a bound: the nominal episode's length is not known beforehand)."""
    if spec.attack == "delay":
        return 1 + math.ceil(math.log2(max(2, math.floor(spec.max_epsilon))))
    if spec.attack == "failure":
        return 8
    return 1 + max(0, math.ceil(math.log2(spec.max_epsilon / spec.tolerance)))


def bisect_whole(passes: Callable[[int], bool], safe: int, far: int) -> tuple[int, int | None, list[tuple[int, bool]]]:
    """The whole number nearest `far` found passing, between `safe` (known to pass) and `far`,
    with passes monotone from safe to far. -> (found, first failing beyond it or None, probes)"""
    probes: list[tuple[int, bool]] = []

    def probe(n: int) -> bool:
        ok = passes(n)
        probes.append((n, ok))
        return ok

    if far == safe or probe(far):
        return far, None, probes
    ok, bad = safe, far
    while abs(bad - ok) > 1:
        mid = (ok + bad) // 2
        if probe(mid):
            ok = mid
        else:
            bad = mid
    return ok, bad, probes


def failure_fraction(step: int, nominal_steps: int) -> float:
    """The largest fraction f whose stop step max(1, ceil(f * N0)) is `step` (s / N0, nudged
    down where rounding would move it a step later)."""
    f = step / nominal_steps
    while stop_step(f, nominal_steps) > step:
        f = math.nextafter(f, 0.0)
    return f


def _whole_radius(
    spec: RadiusSpec, nominal: Condition, gate_passes: Callable[[float], bool], nominal_passes: bool
) -> RadiusResult:
    """The radius of `delay` (whole steps) or `failure` (stop steps), see the module's note."""
    if spec.attack == "delay":
        to_eps: Callable[[int], float] = float
        safe, far, step = 0, max(1, math.floor(spec.max_epsilon)), 1.0
    else:
        n0 = max(1, round(nominal.steps_mean))

        def to_eps(s: int) -> float:
            return failure_fraction(s, n0) if s <= n0 else 1.0

        safe, far, step = n0 + 1, 1, 1.0 / n0
    if not nominal_passes:
        found, failed, probes = safe, safe, []
    else:
        found, failed, probes = bisect_whole(lambda n: gate_passes(to_eps(n)), safe, far)
    radius = 0.0 if found == safe and spec.attack == "delay" else to_eps(found)
    return RadiusResult(
        attack=spec.attack,
        tolerance=step,
        max_epsilon=to_eps(far),
        robustness_radius=radius,
        bracket=(radius, None if failed is None else to_eps(failed)),
        probes=[RadiusProbe(epsilon=to_eps(n), passed=ok) for n, ok in probes],
        certified_max_shift=None,
        certified_radius=None,
        certified_bracket=None,
        certified_probes=[],
    )


def bisect(
    passes: Callable[[float], tuple[bool, float | None]], spec: RadiusSpec, start_passes: bool = True
) -> tuple[float, tuple[float, float | None], list[RadiusProbe]]:
    """Largest eps in [0, max_epsilon] found with passes(eps), to spec.tolerance."""
    probes: list[RadiusProbe] = []
    if not start_passes:
        # The nominal condition already fails: no epsilon is safe.
        return 0.0, (0.0, 0.0), probes

    def probe(eps: float) -> bool:
        ok, value = passes(eps)
        probes.append(RadiusProbe(epsilon=eps, passed=ok, value=value))
        return ok

    lo, hi = 0.0, spec.max_epsilon
    if probe(hi):
        return hi, (hi, None), probes
    while hi - lo > spec.tolerance:
        mid = (lo + hi) / 2
        if probe(mid):
            lo = mid
        else:
            hi = mid
    return lo, (lo, hi), probes


def search_radius(
    spec: RadiusSpec,
    gate: GateSpec,
    nominal: Condition,
    reference: Reference | None,
    run_at: Callable[[float], Condition],
    certified_bound: Callable[[float], float],
) -> RadiusResult:
    """Both radii of spec.attack: bisection for the largest epsilon at which `gate` passes on the
    nominal condition and on the attack at that epsilon (`run_at(eps)` runs that condition),
    then, when a shift bound is known (spec.max_shift, else the gate's
    max_certified_action_shift), for the largest at which `certified_bound(eps)` stays under it.

    Args:
        spec: the attack, the largest epsilon worth trying, the bracket's width.
        gate: the thresholds judged at every probe (the request's, or GateSpec()).
        nominal: the report's nominal condition, the baseline of every probe.
        reference: the report's reference block, for the gate's max_optimality_gap.
        run_at: the attacked condition at an epsilon, scored against `nominal`.
        certified_bound: the certified action-shift bound at an epsilon (SPEC §6).

    Returns:
        The report's robustness_radius, every probe listed."""

    def gate_passes(eps: float) -> tuple[bool, float | None]:
        return judge([nominal, run_at(eps)], gate, reference).passed, None

    nominal_passes = judge([nominal], gate, reference).passed
    if spec.attack in ("delay", "failure"):
        return _whole_radius(spec, nominal, lambda eps: gate_passes(eps)[0], nominal_passes)
    radius, bracket, probes = bisect(gate_passes, spec, nominal_passes)
    max_shift = spec.max_shift if spec.max_shift is not None else gate.max_certified_action_shift
    if get_attack(spec.attack).target != "observation":
        max_shift = None  # no ball, no certificate (SPEC §6b)
    certified = None
    if max_shift is not None:

        def proved(eps: float) -> tuple[bool, float | None]:
            bound = certified_bound(eps)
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


__all__ = ["RadiusProbe", "RadiusResult", "RadiusSpec", "bisect", "expected_probes", "search_radius"]
