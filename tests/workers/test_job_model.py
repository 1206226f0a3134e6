"""The job row has one definition: the table. Job's fields are its columns (the store's mapper
is derived from them), so a field without a column, or one whose nullability differs, fails
here rather than in a query."""

from __future__ import annotations

import dataclasses
import types
import typing

from harvest_store.tables import jobs
from tests.workers.job_helpers import make_payload
from workers.jobs import Job
from workers.store import JobStore


def test_every_job_field_is_a_column_of_the_same_nullability() -> None:
    hints = typing.get_type_hints(Job)
    for field in dataclasses.fields(Job):
        assert field.name in jobs.c, f"Job.{field.name} has no column in harvest_store.tables.jobs"
        annotation = hints[field.name]
        optional = isinstance(annotation, types.UnionType) and type(None) in annotation.__args__
        assert jobs.c[field.name].nullable == optional, field.name


def test_the_mapper_reads_every_field(store: JobStore) -> None:
    job, _ = store.enqueue(owner="key_a", payload=make_payload(2), idempotency_key="k", request_sha256="d" * 64)
    read = store.get("key_a", job.id)
    assert read == job
    assert (read.idempotency_key, read.request_sha256, read.payload, read.max_attempts) == (
        "k",
        "d" * 64,
        make_payload(2),
        3,
    )
    assert read.parent_id is None and read.tasks is None and read.cancel_requested is False


def _core_read(store: JobStore, owner: str, job_id: str) -> Job | None:
    """The same read through SQLAlchemy Core and its types: what JobStore.get's driver-cursor
    read must agree with."""
    from sqlalchemy import select

    from workers.rows import job_of

    with store.db.read() as conn:
        row = conn.execute(
            select(jobs).where(jobs.c.owner == owner, jobs.c.id == job_id, jobs.c.parent_id.is_(None))
        ).first()
    return None if row is None else job_of(row)


def test_the_driver_cursor_read_is_the_core_read(store: JobStore) -> None:
    """JobStore.get goes through the DB-API cursor (the JSON columns as text, decoded by the
    mapper): on either database it returns the Job that Core's typed read returns, at every
    stage of a job's life, and nothing of another owner."""
    report = {"conditions": [{"name": "nominal", "mean": 0.25, "n": 3}], "gate": {"passed": True}, "note": "é ✓"}
    queued, _ = store.enqueue(
        owner="key_a", payload=make_payload(3), idempotency_key="k", request_sha256="e" * 64, estimated_seconds=1.5
    )
    done, _ = store.enqueue(owner="key_a", payload=make_payload(4))
    assert store.get("key_a", queued.id) == _core_read(store, "key_a", queued.id) == queued
    claim = store.claim("w1", 30)
    assert claim is not None and claim.job.id == queued.id
    store.request_cancel("key_a", queued.id)  # running: flagged, a boolean column set
    running = store.get("key_a", queued.id)
    assert running is not None and running.cancel_requested is True and running.status.value == "running"
    assert running == _core_read(store, "key_a", queued.id)
    from workers.jobs import JobStatus

    assert store.finish(
        queued.id, claim.lease_token, JobStatus.CANCELLED, error="cancelled on request"
    )  # result: JSON null
    cancelled = store.get_with_result_json("key_a", queued.id)
    assert cancelled is not None and cancelled[1] is None and cancelled[0] == _core_read(store, "key_a", queued.id)
    claim = store.claim("w1", 30)
    assert claim is not None and claim.job.id == done.id
    assert store.finish(done.id, claim.lease_token, JobStatus.SUCCEEDED, result=report)
    read = store.get("key_a", done.id)
    assert read is not None and read.result == report and read.finished_at is not None
    assert read == _core_read(store, "key_a", done.id)
    with_text = store.get_with_result_json("key_a", done.id)
    assert with_text is not None
    import json

    assert with_text[0] == dataclasses.replace(read, result=None) and json.loads(with_text[1] or "") == report
    assert store.get("key_b", done.id) is None and store.get_with_result_json("key_b", done.id) is None  # per owner
    assert store.get("key_a", "ev_" + "0" * 24) is None


def test_the_driver_cursor_read_raises_sqlalchemy_errors(store: JobStore) -> None:
    """A failing read through the driver's cursor raises SQLAlchemy's exception, as every other
    read does (the worker and the service catch those), and the pool stays usable."""
    import pytest
    from sqlalchemy import column, select, table
    from sqlalchemy.exc import DBAPIError

    with store.db.write() as conn:
        conn.exec_driver_sql("CREATE TABLE fetch_probe (x INTEGER)")
    query = select(table("fetch_probe", column("x")).c.x)
    assert store.db.fetch_one(query, {}) is None
    with store.db.write() as conn:
        conn.exec_driver_sql("DROP TABLE fetch_probe")
    with pytest.raises(DBAPIError):
        store.db.fetch_one(query, {})
    job, _ = store.enqueue(owner="key_a", payload=make_payload(1))
    assert store.get("key_a", job.id) == job
