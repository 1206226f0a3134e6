"""schemathesis against the app's own OpenAPI document: generated requests, valid and invalid,
must never produce a 5xx, and every error must be a problem document. Bounded (a few dozen
examples per operation, derandomised) so the run is quick and repeatable.

The apps are built at import (schemathesis needs the schema then) but touch nothing until the
first request; each test's fixture prepares its database and a key first."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from harvest_store.db import Database
from service.auth import create_key
from service.main import create_app
from service.migrate import upgrade
from tests.service.api_helpers import TestClient, bearer, make_settings, upload
from tests.workers.pg_schema import new_schema_name, postgres_schema_url, schema_url

EXAMPLES = 25
_DIR = Path(tempfile.mkdtemp(prefix="harvest-fuzz-"))
atexit.register(shutil.rmtree, _DIR, ignore_errors=True)
_PG_SCHEMA = new_schema_name()
SQLITE_SETTINGS = make_settings(_DIR / "sqlite")
PG_SETTINGS = make_settings(_DIR / "pg", database_url=schema_url(_PG_SCHEMA))
sqlite_app = create_app(SQLITE_SETTINGS)
pg_app = create_app(PG_SETTINGS)


def _modes(schema: Any) -> Any:
    schema.config.generation.update(
        modes=[schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE],
        deterministic=True,
        allow_x00=True,  # NUL characters, which PostgreSQL text refuses
    )
    return schema


def _load(app: Any) -> Any:
    # Like schemathesis.openapi.from_asgi, minus the request that would start the app (and
    # migrate a database no fixture has prepared yet) at import time.
    schema = schemathesis.openapi.from_dict(app.openapi())
    schema.app = app
    return _modes(schema)


sqlite_schema = _load(sqlite_app)
pg_schema = _load(pg_app)


def _prepare(app: Any, settings_: Any, policy_bytes: bytes) -> str:
    upgrade(settings_.database_url)
    db = Database(settings_.database_url)
    token = create_key(db, "fuzz")[1]
    db.dispose()
    with TestClient(app) as client:  # a real policy, so that some references resolve
        assert upload(client, token, policy_bytes).status_code == 201
    return token


@pytest.fixture(scope="module")
def sqlite_token(policy_bytes: bytes) -> str:
    return _prepare(sqlite_app, SQLITE_SETTINGS, policy_bytes)


@pytest.fixture(scope="module")
def pg_token(policy_bytes: bytes) -> Iterator[str]:
    for _url in postgres_schema_url(_PG_SCHEMA):
        yield _prepare(pg_app, PG_SETTINGS, policy_bytes)


def _check(case: Any, token: str) -> None:
    response = case.call(headers=bearer(token))
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}"
    )
    if response.status_code >= 400:
        content_type = {k.lower(): v for k, v in response.headers.items()}.get("content-type", [""])[0]
        assert content_type.startswith("application/problem+json"), (
            f"{response.status_code} {content_type}: {response.text[:300]}"
        )
        problem = response.json()
        assert problem["status"] == response.status_code and problem["detail"]


_HYPOTHESIS = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


@sqlite_schema.parametrize()
@_HYPOTHESIS
def test_fuzz_sqlite(case: Any, sqlite_token: str) -> None:
    _check(case, sqlite_token)


@pytest.mark.postgres
@pg_schema.parametrize()
@_HYPOTHESIS
def test_fuzz_postgres(case: Any, pg_token: str) -> None:
    _check(case, pg_token)
