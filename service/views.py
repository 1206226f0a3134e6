"""The wire's views of a stored job (harvest_wire.schemas): an evaluation as lists show it, with
its report, and as the most polled route sends it."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from datetime import UTC, datetime
from typing import Any

from harvest_core.evaluation.cost import eta_seconds
from harvest_core.evaluation.report import report_format
from harvest_wire.report import Report
from harvest_wire.schemas import EvaluationPublic, EvaluationSummary, JobStatus, verdict_of
from workers.jobs import Job


def timestamp(epoch: float | None) -> datetime | None:
    return None if epoch is None else datetime.fromtimestamp(epoch, tz=UTC)


def summary_of(job: Job, gate_passed: bool | None = None) -> EvaluationSummary:
    """The job as lists show it. `gate_passed`: the report's gate.passed, for a job listed
    without its report."""
    return EvaluationSummary(**_summary_fields(job, gate_passed))


def public_of(job: Job, gate_passed: bool | None = None, *, result_json: str | None = None) -> EvaluationPublic:
    """The job with its report. `result_json`: the report as stored text, for a job read without
    its decoded `result` (JobStore.get_with_result_json): pydantic validates it from text, a third
    of the cost of json.loads and then validating the Python (docs/benchmarks.md, API)."""
    if result_json is not None:
        result = Report.model_validate_json(result_json)
    else:
        result = Report.model_validate(job.result) if job.result is not None else None
    if result is not None and result.gate is not None:
        gate_passed = result.gate.passed
    return EvaluationPublic(**_summary_fields(job, gate_passed), result=result)


def public_json_of(job: Job, result_json: str | None) -> str:
    """`public_of(job, result_json=...)` as JSON (by alias, as FastAPI dumps). A report the worker
    stored as `Report` serialises it here and now (job.result_format, report_format()) is those
    bytes: it goes into the JSON as it is, neither validated nor serialised again (on the most
    polled route, most of a finished job's cost: docs/benchmarks.md, API). Any other (stored by a
    harvest whose Report differs, or untagged) is validated. The rest of the body is serialised
    once per Job object where it cannot change (`_HEADS`)."""
    if result_json is None:
        if job.result is not None:
            return public_of(job).model_dump_json(by_alias=True)
        return _HEADS.head(job, None)
    if job.result_format != report_format():
        return public_of(job, result_json=result_json).model_dump_json(by_alias=True)
    # `result` is the last field: the rest serialised as ever, the stored text in its place.
    head = _HEADS.head(job, job.gate_passed)
    if not head.endswith(_NO_RESULT):
        raise AssertionError(f"EvaluationPublic's JSON no longer ends with {_NO_RESULT!r}")
    return f'{head[: -len(_NO_RESULT)]},"result":{result_json}}}'


_NO_RESULT = ',"result":null}'


class _Heads:
    """EvaluationPublic's JSON of a job without its report, kept for the last `size` Job objects
    whose body cannot change: every job's but a running one's, whose ETA moves with the clock.
    Kept by the object, not its value: JobStore.get_with_result_json hands back the same Job for
    a row that has not changed (workers.rows.DecodedJobs), so a job polled while it waits is
    serialised once; any other Job is serialised afresh. An entry holds its Job, so that no other
    object can take its id while it is kept."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._kept: dict[tuple[int, bool | None], tuple[Job, str]] = {}
        self._lock = threading.Lock()  # the API serialises on its event loop and in its threadpool

    def head(self, job: Job, gate_passed: bool | None) -> str:
        key = (id(job), gate_passed)
        found = self._kept.get(key)
        if found is not None and found[0] is job:
            return found[1]
        head = EvaluationPublic(**_summary_fields(job, gate_passed), result=None).model_dump_json(by_alias=True)
        if job.status is not JobStatus.RUNNING:
            with self._lock:
                while len(self._kept) >= self.size:
                    del self._kept[next(iter(self._kept))]  # the oldest kept first
                self._kept[key] = (job, head)
        return head


_HEADS = _Heads()


# EvaluationSummary's fields are filled by name: from the Job field of that name (times as
# datetimes), else from the payload field of that name, except the two the payload names
# otherwise (below) and the four _summary_fields computes. A field added to the summary under
# a job's or payload's name therefore needs no code here.
_PAYLOAD_NAMES = {"scenario": "scenario_ref", "policy": "policy_id"}
_JOB_NAMES = frozenset(f.name for f in dataclasses.fields(Job))
# The fields _summary_fields computes (its `computed`, by these names).
_COMPUTED_FIELDS = ("progress", "has_result", "verdict", "eta_seconds")
_COMPUTED, _JOB, _TIME, _PAYLOAD = range(4)


def _field_sources() -> tuple[tuple[str, int, str], ...]:
    """(field, where its value comes from, the attribute read there), in the summary's order:
    decided once, since the models are fixed (on the most polled route, deciding it per request
    cost more than filling the fields)."""
    sources = []
    for name, info in EvaluationSummary.model_fields.items():
        if name in _COMPUTED_FIELDS:
            sources.append((name, _COMPUTED, name))
        elif name in _JOB_NAMES and name not in _PAYLOAD_NAMES:
            sources.append((name, _TIME if info.annotation in (datetime, datetime | None) else _JOB, name))
        else:
            sources.append((name, _PAYLOAD, _PAYLOAD_NAMES.get(name, name)))
    return tuple(sources)


_FIELD_SOURCES = _field_sources()


def _summary_fields(job: Job, gate_passed: bool | None) -> dict[str, Any]:
    computed = {
        "progress": min(1.0, max(0.0, job.progress)) if math.isfinite(job.progress) else 0.0,
        "has_result": job.status is JobStatus.SUCCEEDED,
        "verdict": verdict_of(job.status, gate_passed),
        "eta_seconds": _eta(job),
    }
    payload = job.payload
    fields: dict[str, Any] = {}
    for name, source, attr in _FIELD_SOURCES:
        if source == _JOB:
            fields[name] = getattr(job, attr)
        elif source == _PAYLOAD:
            fields[name] = getattr(payload, attr)
        elif source == _TIME:
            fields[name] = timestamp(getattr(job, attr))
        else:
            fields[name] = computed[name]
    return fields


def _eta(job: Job) -> float | None:
    if job.status is JobStatus.SUCCEEDED:
        return 0.0
    if job.status.terminal:
        return None
    # Elapsed by this process's clock against the database's started_at: the same clock on
    # one host; across hosts, off by their skew (seconds), which an ETA can bear.
    elapsed = (
        None if job.status is JobStatus.QUEUED or job.started_at is None else max(0.0, time.time() - job.started_at)
    )
    return eta_seconds(job.estimated_seconds, job.progress if math.isfinite(job.progress) else 0.0, elapsed)
