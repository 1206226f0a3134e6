"""Fixtures for the API: an app on a fresh SQLite database (PostgreSQL where marked), API keys
for two owners, and a valid policy bundle for the paper's 4-target scenario."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from harvest_core.policies.bundle import bundle_bytes
from harvest_core.policies.network import init_bundle
from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, make_settings


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def each_db_settings(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Settings]:
    """Settings on SQLite, then on a fresh PostgreSQL schema: for tests whose SQL differs
    between the two (JSON, locking)."""
    if request.param == "sqlite":
        yield make_settings(tmp_path)
    else:
        from tests.workers.pg_schema import postgres_schema_url

        for url in postgres_schema_url():
            yield make_settings(tmp_path, database_url=url)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return make_settings(tmp_path)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:  # the lifespan migrates the database
        yield c


@pytest.fixture
def db(client: TestClient, settings: Settings) -> Iterator[Database]:
    database = Database(settings.database_url)
    yield database
    database.dispose()


@pytest.fixture
def token(db: Database) -> str:
    return create_key(db, "alice")[1]


@pytest.fixture
def other_token(db: Database) -> str:
    return create_key(db, "bob")[1]


@pytest.fixture(scope="session")
def policy_bytes() -> bytes:
    return bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=0))
