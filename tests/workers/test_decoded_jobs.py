"""DecodedJobs (workers.rows): a polled row that has not changed is not decoded again, and a row
that changed in any column is; JobStore.get_with_result_json reads through it."""

from __future__ import annotations

from typing import Any

import pytest

from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus
from workers.rows import TEXT_DECODE, DecodedJobs, job_from
from workers.store import JobStore


def _row(**changes: Any) -> dict[str, Any]:
    row = {
        "id": "ev_" + "0" * 24,
        "owner": "key_a",
        "status": "queued",
        "payload": make_payload(1).model_dump_json(),
        "progress": 0.0,
        "cancel_requested": 0,
        "gate_passed": None,
        "created_at": 1.5,
    }
    return row | changes


def test_an_unchanged_row_gives_the_same_job_and_a_changed_one_a_new_job() -> None:
    kept = DecodedJobs()
    first = kept.job(_row())
    assert first == job_from(_row(), TEXT_DECODE)
    assert kept.job(_row()) is first  # equal values in fresh objects, as the driver gives them
    for change in ({"status": "failed"}, {"progress": 0.5}, {"payload": make_payload(2).model_dump_json()}):
        other = kept.job(_row(**change))
        assert other is not first and other == job_from(_row(**change), TEXT_DECODE)
    running = _row(status="running", progress=0.5)
    assert kept.job(running) == job_from(running, TEXT_DECODE) and kept.job(running) is not kept.job(running)
    assert kept.job(_row(extra=None)) is not first  # another column, even a null one


def test_it_keeps_the_last_rows_only_and_keeps_no_failed_decoding() -> None:
    kept = DecodedJobs(size=2)
    a = kept.job(_row(created_at=1.0))
    kept.job(_row(created_at=2.0))
    kept.job(_row(created_at=3.0))  # a is the oldest: dropped
    assert len(kept._jobs) == 2 and kept.job(_row(created_at=1.0)) is not a
    with pytest.raises(ValueError):
        kept.job(_row(payload="{not json"))
    assert all("{not json" not in dict(key)["payload"] for key in kept._jobs)
    unhashable = _row(gate_passed=[1])  # not a key: decoded every time, as without the memo
    assert kept.job(unhashable).gate_passed is True


def test_the_polled_read_sees_every_change_of_the_row(store: JobStore) -> None:
    job, _ = store.enqueue(owner="key_a", payload=make_payload(3))
    read = store.get_with_result_json("key_a", job.id)
    assert read is not None and read[0].status is JobStatus.QUEUED
    again = store.get_with_result_json("key_a", job.id)
    assert again is not None and again[0] is read[0]
    claim = store.claim("w", 30)
    assert claim is not None and claim.job.id == job.id
    running = store.get_with_result_json("key_a", job.id)
    assert running is not None and running[0].status is JobStatus.RUNNING and running[0].attempts == 1
    assert store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result={"x": 1})
    done = store.get_with_result_json("key_a", job.id)
    assert done is not None and done[0].status is JobStatus.SUCCEEDED and done[1] == '{"x": 1}'
