"""Fixtures for the job store and workers: a migrated database per test, on SQLite and, where
reachable, on PostgreSQL (see pg_schema.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from harvest_store.db import Database
from service.migrate import upgrade
from tests.workers.pg_schema import postgres_schema_url
from workers.store import JobStore


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path) -> Iterator[str]:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'jobs.db'}"
        upgrade(url)
        yield url
    else:
        for url in postgres_schema_url():
            upgrade(url)
            yield url


@pytest.fixture
def store(db_url: str) -> Iterator[JobStore]:
    db = Database(db_url, busy_timeout_s=30)
    yield JobStore(db)
    db.dispose()
