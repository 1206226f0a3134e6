"""public_json_of (service.views) serialises a job's body once per Job object where the body
cannot change, and afresh where it can (a running job's ETA moves with the clock); either way
the bytes are those of public_of."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

from service import views
from service.views import public_json_of, public_of
from tests.workers.job_helpers import make_payload
from workers.jobs import Job, JobStatus


def _job(status: JobStatus, **changes: Any) -> Job:
    job = Job(
        id="ev_" + "1" * 24,
        owner="key_a",
        status=status,
        payload=make_payload(1),
        progress=0.25 if status is JobStatus.RUNNING else 0.0,
        result=None,
        error=None,
        attempts=0,
        max_attempts=3,
        cancel_requested=False,
        idempotency_key=None,
        request_sha256=None,
        worker_id=None,
        created_at=1000.0,
        started_at=1010.0 if status is JobStatus.RUNNING else None,
        finished_at=None,
        estimated_seconds=60.0,
    )
    return dataclasses.replace(job, **changes)


def _refuse_to_serialise(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("serialised again")

    monkeypatch.setattr(views, "_summary_fields", refuse)


@pytest.mark.parametrize("status", [JobStatus.QUEUED, JobStatus.FAILED, JobStatus.CANCELLED])
def test_a_job_whose_body_cannot_change_is_serialised_once(monkeypatch: pytest.MonkeyPatch, status: JobStatus) -> None:
    job = _job(status)
    first = public_json_of(job, None)
    assert first == public_of(job).model_dump_json(by_alias=True)
    equal_but_another_object = dataclasses.replace(job)
    _refuse_to_serialise(monkeypatch)
    assert public_json_of(job, None) == first
    with pytest.raises(AssertionError, match="serialised again"):
        public_json_of(equal_but_another_object, None)  # kept by the object, not its value


def test_a_succeeded_jobs_head_is_kept_and_its_report_is_put_in_each_time(monkeypatch: pytest.MonkeyPatch) -> None:
    from harvest_core.evaluation.report import report_format

    job = _job(JobStatus.SUCCEEDED, progress=1.0, result_format=report_format(), gate_passed=True)
    first = public_json_of(job, '{"a":1}')
    _refuse_to_serialise(monkeypatch)
    second = public_json_of(job, '{"b":2}')
    assert first.endswith(',"result":{"a":1}}') and second.endswith(',"result":{"b":2}}')
    assert first.removesuffix('{"a":1}}') == second.removesuffix('{"b":2}}')


def test_a_running_jobs_body_follows_the_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    job = _job(JobStatus.RUNNING)
    monkeypatch.setattr(views.time, "time", lambda: 1020.0)  # 10 s in, a quarter done: 30 s to go
    assert '"eta_seconds":30.0' in public_json_of(job, None)
    monkeypatch.setattr(views.time, "time", lambda: 1030.0)
    later = public_json_of(job, None)
    assert '"eta_seconds":60.0' in later and later == public_of(job).model_dump_json(by_alias=True)
