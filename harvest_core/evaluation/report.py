"""The evaluation report (SPEC §7): its models, and the statistics of one condition."""

from __future__ import annotations

import functools
import hashlib
import json
import math
from typing import Any

import numpy as np
import pydantic_core

from harvest_core import __version__
from harvest_wire.report import (
    BOOTSTRAP_RESAMPLES,
    CI_METHOD,
    MAX_SEED,
    NOMINAL,
    Condition,
    EctStats,
    GateCheck,
    GateResult,
    RadiusResult,
    Reference,
    Report,
    Trajectory,
    WorstCase,
)

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "CI_METHOD",
    "MAX_SEED",
    "NOMINAL",
    "Condition",
    "EctStats",
    "GateCheck",
    "GateResult",
    "RadiusResult",
    "Reference",
    "Report",
    "Trajectory",
    "WorstCase",
    "degradation",
    "ect_stats",
    "first_non_finite",
    "report_format",
]


def first_non_finite(value: Any, path: str = "report") -> str | None:
    """Where the first NaN or infinity in a report (as model_dump(mode="json") gives it) is, e.g.
    "report.conditions[1].diagnostics.kl", or None: JSON has no such numbers, and the schema
    says every number is one."""
    stack: list[tuple[Any, str]] = [(value, path)]
    while stack:
        item, where = stack.pop()
        if isinstance(item, float):
            if not math.isfinite(item):
                return where
        elif isinstance(item, dict):
            stack.extend((v, f"{where}.{k}") for k, v in reversed(item.items()))
        elif isinstance(item, list | tuple):
            stack.extend((v, f"{where}[{i}]") for i, v in reversed(list(enumerate(item))))
    return None


@functools.cache
def report_format() -> str:
    """The tag of the JSON `Report` serialises here and now: a report stored as its text with this
    tag (workers: jobs.result_format) is those bytes, and the API returns it without validating it
    again; any other tag (none, or another harvest's) is validated.
    Computed at first use (the schema takes milliseconds), once per process."""
    # What decides the bytes: Report's fields (the schema, defaults included), the code around
    # them (harvest's version: an exclude_if or a serializer changes no schema) and the
    # serialiser (pydantic-core's version: float spelling).
    schema = json.dumps(Report.model_json_schema(mode="serialization"), sort_keys=True)
    digest = hashlib.sha256(f"{schema}|{__version__}|{pydantic_core.__version__}".encode()).hexdigest()
    return "report-" + digest[:16]


def degradation(ect: float, nominal_mean: float) -> float | None:
    """How much longer the mission takes than nominally: ect / nominal_mean - 1 (SPEC §7), the
    one rule the report's `degradation` and the gate's check share. 0.0 when both are 0 (a
    scenario with nothing to do takes no longer under attack); None where it is undefined: a
    nominal mean ECT of 0 against a positive ECT, or either not finite."""
    if not (math.isfinite(ect) and math.isfinite(nominal_mean)):
        return None
    if nominal_mean > 0:
        return ect / nominal_mean - 1.0
    return 0.0 if ect == nominal_mean == 0 else None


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
