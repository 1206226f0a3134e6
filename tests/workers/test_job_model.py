"""The job row has one definition: the table. Job's fields are its columns (the store's mapper
is derived from them), so a field without a column, or one whose nullability differs, fails
here rather than in a query."""

from __future__ import annotations

import dataclasses
import types
import typing

from tests.workers.job_helpers import make_payload
from workers.jobs import Job
from workers.store import JobStore
from workers.tables import jobs


def test_every_job_field_is_a_column_of_the_same_nullability() -> None:
    hints = typing.get_type_hints(Job)
    for field in dataclasses.fields(Job):
        assert field.name in jobs.c, f"Job.{field.name} has no column in workers.tables.jobs"
        annotation = hints[field.name]
        optional = isinstance(annotation, types.UnionType) and type(None) in annotation.__args__
        assert jobs.c[field.name].nullable == optional, field.name


def test_the_mapper_reads_every_field(store: JobStore) -> None:
    job, _ = store.enqueue(owner="key_a", payload=make_payload(2), idempotency_key="k", request_sha256="d" * 64)
    read = store.get("key_a", job.id)
    assert read == job
    assert (read.idempotency_key, read.request_sha256, read.payload, read.max_attempts) == ("k", "d" * 64, make_payload(2), 3)
    assert read.parent_id is None and read.tasks is None and read.cancel_requested is False
