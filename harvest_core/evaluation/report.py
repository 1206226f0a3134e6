"""The evaluation report (SPEC §7): its models, and the statistics of one condition."""

from __future__ import annotations

import functools
import hashlib
import json

import numpy as np
import pydantic_core
from pydantic import BaseModel, Field

from harvest_core import __version__
from harvest_core.evaluation.baseline import BaselineComparison
from harvest_core.evaluation.radius import RadiusResult
from harvest_core.sim.scenario import Termination

CI_METHOD = (
    "percentile bootstrap of the mean ECT, 2000 resamples, indices from a SplitMix64 stream seeded from the"
    " evaluation seed"
)
BOOTSTRAP_RESAMPLES = 2000
# A report's seed is 0..MAX_SEED wherever it is given (the CLI, the API, evaluate): it is
# hashed into every condition's seed, and one range means one answer to "is this seed valid".
MAX_SEED = 2**63 - 1


class EctStats(BaseModel):
    mean: float
    std: float = Field(description="ddof 1; 0 for one episode")
    min: float
    max: float
    p50: float
    p95: float
    ci95: tuple[float, float] = Field(description="95% interval of the mean (see the report's ci_method)")


class Trajectory(BaseModel):
    positions: list[list[list[float]]] = Field(description="N+1 rows of M [x, y] points")
    collected: list[list[float]] = Field(description="N+1 rows of T collected amounts")


class Condition(BaseModel):
    attack: str
    epsilon: float
    episodes: int
    ect: EctStats
    completion_rate: float
    steps_mean: float
    hover_time_mean: float
    travel_time_mean: float
    target_completion_time_mean: list[float]
    degradation: float = Field(description="mean ECT / nominal mean ECT - 1")
    action_shift_mean: float = Field(
        description="mean over steps and agents of |displacement taken - displacement for the true state|"
    )
    action_shift_max: float = Field(
        0.0, description="largest per-agent |displacement taken - displacement for the true state| over every step"
    )
    certified_action_shift_max: float | None = Field(
        None,
        description="proved upper bound (IBP or tighter, the smaller per state) of the per-agent action shift over the "
        "epsilon-ball, maximised over the nominal trajectory's states (SPEC §6); null for the nominal "
        "condition",
    )
    certified_action_shift_ibp_max: float | None = Field(
        None, description="the same bound by interval bound propagation alone (looser), for comparison"
    )
    attack_settings: dict[str, object] = Field(default_factory=dict)
    diagnostics: dict[str, float] = Field(default_factory=dict)
    sample_trajectory: Trajectory


class GateCheck(BaseModel):
    attack: str
    epsilon: float
    metric: str
    value: float | None
    threshold: float
    passed: bool
    message: str


class GateResult(BaseModel):
    passed: bool
    checks: list[GateCheck]
    thresholds: dict[str, float | int | bool | str] = Field(
        default_factory=dict,
        description="the gate that applied: every threshold set (a preset expanded), use_ci_bound, and the preset "
        "named, if any; empty in reports from before it was recorded",
    )


class Reference(BaseModel):
    """How good the nominal ECT is (SPEC v2 §7): against the best plan known and a proved bound."""

    lower_bound: float = Field(description="SPEC §4 lower bound: no policy or plan does better")
    best_known_ect: float = Field(description="least ECT known for the scenario (a plan run now, or this policy)")
    best_known_source: str
    optimality_gap: float = Field(description="nominal mean ECT / best_known_ect - 1")
    lower_bound_gap: float = Field(
        description="nominal mean ECT / lower_bound - 1: a proved upper bound on the true gap"
    )
    warning: str | None = Field(
        default=None,
        exclude_if=lambda value: value is None,
        description="there when the reference plan was no better than the policy itself (the gap is then 0 by "
        "construction)",
    )


class Report(BaseModel):
    scenario_sha256: str
    policy_sha256: str
    seed: int
    episodes: int
    version: str
    termination: Termination = Field(description="the scenario's termination rule (SPEC §4): data or arrival")
    ci_method: str = CI_METHOD
    conditions: list[Condition]
    # SPEC §7: there only when a reference was asked for (the CLI and the API alike).
    reference: Reference | None = Field(default=None, exclude_if=lambda value: value is None)
    gate: GateResult | None = None
    baseline: BaselineComparison | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="present when evaluated against a baseline (champion against challenger): both columns and the "
        "deltas per condition",
    )
    robustness_radius: RadiusResult | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="present when a radius was asked for: bisection on epsilon under one attack "
        "(see harvest_core.evaluation.radius)",
    )


@functools.cache
def report_format() -> str:
    """The tag of the JSON `Report` serialises here and now: a report stored as its text with this
    tag (workers: jobs.result_format) is those bytes, and the API returns it without validating it
    again; any other tag (none: rows from before; another harvest's) is validated as before.
    Computed at first use (the schema takes milliseconds), once per process."""
    # What decides the bytes: Report's fields (the schema, defaults included), the code around
    # them (harvest's version: an exclude_if or a serializer changes no schema) and the
    # serialiser (pydantic-core's version: float spelling).
    schema = json.dumps(Report.model_json_schema(mode="serialization"), sort_keys=True)
    digest = hashlib.sha256(f"{schema}|{__version__}|{pydantic_core.__version__}".encode()).hexdigest()
    return "report-" + digest[:16]


def ect_stats(ect: np.ndarray, rng: np.random.Generator) -> EctStats:
    """Summary of one condition's per-episode ECTs (float64 array of length >= 1)."""
    n = ect.shape[0]
    alike = bool(ect.max() == ect.min())
    # Summation rounding can put the mean of equal values one ulp outside them; clamp it.
    mean = float(ect[0]) if alike else min(max(float(ect.mean()), float(ect.min())), float(ect.max()))
    if n > 1 and not alike:
        # Imported here: numba, which compiles the resampling loop, is for the processes that
        # evaluate, not for every importer of the report's models (the API).
        from harvest_core.evaluation.bootstrap import resampled_means

        resampled = resampled_means(ect, BOOTSTRAP_RESAMPLES, rng)
        low, high = np.percentile(resampled, [2.5, 97.5])
        ci = (min(float(low), mean), max(float(high), mean))
    else:
        # Every episode alike (or only one): the mean is known exactly; no interval to draw.
        ci = (mean, mean)
    return EctStats(
        mean=mean,
        std=float(ect.std(ddof=1)) if n > 1 and not alike else 0.0,
        min=float(ect.min()),
        max=float(ect.max()),
        p50=float(np.percentile(ect, 50)),
        p95=float(np.percentile(ect, 95)),
        ci95=ci,
    )
