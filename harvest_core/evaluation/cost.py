"""What an evaluation will cost, in seconds of one CPU core, before it runs (issue 15).

`request_work` counts the units of work of a request (harvest_core.evaluation.cost_work: its
conditions, episodes, max_steps, agents, targets, the policy's layer sizes, every attack's
settings, the radius and the certificates it implies), in parts that a person can act on;
`estimate` prices them with coefficients measured on this machine by
`benchmarks/cost_calibration.py`, which writes `cost_coefficients.json` next to this file. A
faster kernel changes the coefficients, not this model: rerun that one command.

What it assumes, and why that is the right error to make:
- Every episode runs to max_steps, every target still needed. A policy that completes earlier
  is cheaper (the evaluator simulates only live episodes, and the channel skips a complete
  target's pairs), so the estimate is the most the job can cost, which is what admission
  control needs; the ETA corrects itself from the job's progress.
- The reference plan is priced at its CPU-time budget (DEFAULT_REFERENCE_TIME_LIMIT), the
  most it may take; nothing when it is already cached for the scenario.
- One CPU thread, torch's and BLAS's, as a worker runs (workers.worker).

Pure: no I/O but reading the coefficients file, no HTTP, no SQL."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError
from harvest_core.evaluation.cost_work import (
    FEATURES,
    Network,
    Work,
    certificate_work,
    certified,
    condition_work,
    macs,
    margin_work,
    preparation_work,
    search_rounds,
)

__all__ = [
    "CALIBRATE_COMMAND",
    "COEFFICIENTS_PATH",
    "FEATURES",
    "Coefficients",
    "Estimate",
    "Network",
    "Part",
    "Work",
    "describe",
    "estimate",
    "estimate_request",
    "eta_seconds",
    "load_coefficients",
    "macs",
    "request_work",
    "search_rounds",
]

COEFFICIENTS_PATH = Path(__file__).with_name("cost_coefficients.json")
CALIBRATE_COMMAND = "python benchmarks/cost_calibration.py"


@dataclass(frozen=True)
class Coefficients:
    """Seconds per unit of each kind of work, and where they were measured."""

    seconds: dict[str, float]
    calibration: dict[str, Any] = field(default_factory=dict)

    def price(self, work: Work) -> float:
        return sum(self.seconds.get(name, 0.0) * units for name, units in zip(FEATURES, work.vector(), strict=True))


@lru_cache(maxsize=4)
def load_coefficients(path: Path = COEFFICIENTS_PATH) -> Coefficients:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        seconds = {name: float(data["seconds_per_unit"][name]) for name in FEATURES}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise HarvestError(f"cost coefficients {path} unreadable ({exc}); recalibrate: {CALIBRATE_COMMAND}") from None
    if not all(math.isfinite(v) and v >= 0 for v in seconds.values()):
        raise HarvestError(f"cost coefficients {path} must be finite and >= 0; recalibrate: {CALIBRATE_COMMAND}")
    return Coefficients(seconds, data.get("calibration", {}))


@dataclass(frozen=True)
class Part:
    """One share of an evaluation's cost, named for what would reduce it."""

    name: str  # conditions | attack training | certificates | radius | reference
    field: list[str | int]  # the request field that drives it (for a 422 that names it)
    advice: str
    work: Work = field(default_factory=Work)
    seconds: float = 0.0  # fixed seconds on top of the priced work (the reference plan)


@dataclass(frozen=True)
class Estimate:
    seconds: float
    parts: dict[str, float]  # seconds by part name

    @property
    def largest(self) -> str:
        return max(self.parts, key=self.parts.__getitem__)


def request_work(
    scenario: Any,
    request: Any,
    net: Network,
    episodes: int,
    *,
    reference: bool = False,
    reference_cached: bool = False,
    gate_max_shift: float | None = None,
) -> list[Part]:
    """The parts of an evaluation's cost. `request` is a harvest_core.evaluation.evaluate.CheckedRequest
    (its conditions, parsed attack settings and radius); `scenario` a Scenario."""
    from harvest_core.evaluation.radius import expected_probes
    from harvest_core.planning.gap import DEFAULT_REFERENCE_TIME_LIMIT

    steps = scenario.max_steps
    conditions, training, certificates = Work(), Work(), Work()
    attacked_epsilons: set[float] = set()
    for spec in request.conditions:
        settings = request.settings.get(spec.attack)
        conditions += condition_work(spec.attack, net, steps, episodes, settings)
        training += preparation_work(spec.attack, net, steps, settings, spec.epsilon)
        if not spec.is_nominal and certified(spec.attack):
            attacked_epsilons.add(spec.epsilon)
    # One certificate per distinct epsilon of an attacked condition (evaluate's `certify`), and
    # a lattice head's argmax margin once there is a nominal trajectory (always).
    certificates += len(attacked_epsilons) * certificate_work(net, steps) + margin_work(net, steps)
    parts = [
        Part("conditions", ["body", "episodes"], "ask for fewer episodes, attacks or epsilons", conditions),
        Part(
            "attack training",
            ["body", "attack_settings"],
            "train the learned/optimal adversaries less (iterations, generations, population, restarts) or drop them",
            training,
        ),
        Part("certificates", ["body", "epsilons"], "ask for fewer epsilons", certificates),
    ]
    spec = request.radius
    if spec is not None:
        probes = expected_probes(spec)
        settings = request.settings.get(spec.attack)
        # Each probe: one condition at a new epsilon (with its preparation and certificate).
        probe = condition_work(spec.attack, net, steps, episodes, settings) + preparation_work(
            spec.attack, net, steps, settings, spec.max_epsilon
        )
        if certified(spec.attack):
            probe += certificate_work(net, steps)
        work = probes * probe
        shift = spec.max_shift if spec.max_shift is not None else gate_max_shift
        if shift is not None and certified(spec.attack):
            work += probes * certificate_work(net, steps)  # the certified radius's bisection
        parts.append(
            Part(
                "radius", ["body", "radius"], "widen radius.tolerance or lower radius.max_epsilon (fewer probes)", work
            )
        )
    if reference and not reference_cached:
        parts.append(
            Part(
                "reference",
                ["body", "reference"],
                "ask without the reference (planned once per scenario, then cached)",
                seconds=DEFAULT_REFERENCE_TIME_LIMIT,
            )
        )
    return parts


def estimate(parts: Iterable[Part], coefficients: Coefficients | None = None) -> Estimate:
    coefficients = coefficients or load_coefficients()
    priced = {p.name: coefficients.price(p.work) + p.seconds for p in parts}
    return Estimate(sum(priced.values()), priced)


def estimate_request(
    scenario: Any, request: Any, bundle: Any, episodes: int, *, reference: bool = False, reference_cached: bool = False
) -> tuple[Estimate, list[Part]]:
    """The estimate of a checked request (harvest_core.evaluation.request.CheckedRequest) for a
    policy bundle, and its parts: the one estimate path, which the service's submission and
    `harvest evaluate --estimate` both take. `reference_cached`: the reference plan is known
    already (it then costs nothing)."""
    shift = request.gate.max_certified_action_shift if request.gate is not None else None
    parts = request_work(
        scenario,
        request,
        Network.of_bundle(bundle),
        episodes,
        reference=reference,
        reference_cached=reference_cached,
        gate_max_shift=shift,
    )
    return estimate(parts), parts


def eta_seconds(estimated: float | None, progress: float, elapsed: float | None) -> float | None:
    """Seconds still to run: from the rate of progress so far once there is some, else the
    estimate minus the time already spent (never below 0); None before the job starts
    without an estimate, or once there is nothing left."""
    if elapsed is None:  # queued: all of it is still to run
        return estimated
    if progress >= 1.0:
        return 0.0
    if progress > 0.0:
        return max(0.0, elapsed * (1.0 - progress) / progress)
    return None if estimated is None else max(0.0, estimated - elapsed)


def describe(estimate_: Estimate, limit: float, parts: Sequence[Part]) -> tuple[str, list[str | int]]:
    """The 422's detail and the field to name: the estimate, its parts, what to reduce."""
    shares = ", ".join(
        f"{name} {s:.3g} s" for name, s in sorted(estimate_.parts.items(), key=lambda kv: -kv[1]) if s > 0
    )
    top = next(p for p in parts if p.name == estimate_.largest)
    msg = (
        f"estimated {estimate_.seconds:.3g} s of CPU ({shares}), over this server's limit of {limit:.3g} s; "
        f"most of it is {top.name}: {top.advice}"
    )
    return msg, top.field
