"""GET /v1/evaluations/{id}, the most polled route: one dependency resolves its caller (with the
same 401s and 404s as every /v1 route), and its read runs on the event loop where it cannot wait,
in a thread otherwise (docs/benchmarks.md, API)."""

from __future__ import annotations

from typing import Any

import pytest

import service.routes.evaluations as evaluations
from service.auth import authenticate
from tests.service.api_helpers import TestClient, assert_problem, bearer
from tests.workers.job_helpers import make_payload
from workers.db import Database
from workers.store import JobStore


@pytest.fixture
def job_id(db: Database, token: str) -> str:
    owner = authenticate(db, token)
    assert owner is not None
    return JobStore(db).enqueue(owner=owner, payload=make_payload(1))[0].id


def test_polling_needs_the_owners_bearer_token(client: TestClient, token: str, other_token: str, job_id: str) -> None:
    path = f"/v1/evaluations/{job_id}"
    for headers in ({}, {"Authorization": ""}, {"Authorization": "Bearer"}, {"Authorization": f"Basic {token}"}):
        got = client.get(path, headers=headers)
        assert_problem(got, 401)
        assert got.headers["www-authenticate"] == 'Bearer realm="harvest"'
        assert "missing bearer token" in got.json()["detail"]
    for bad in ("hvst_" + "x" * 43, token + "x", "not-a-harvest-token"):
        got = client.get(path, headers=bearer(bad))
        assert_problem(got, 401)
        assert got.headers["www-authenticate"] == 'Bearer realm="harvest", error="invalid_token"'
    assert client.get(path, headers={"Authorization": f"bearer {token}"}).status_code == 200  # the scheme's case
    assert_problem(client.get(path, headers=bearer(other_token)), 404)  # another owner's job: as if none
    assert_problem(client.get("/v1/evaluations/ev_nonesuch", headers=bearer(token)), 404)
    got = client.get(path, headers=bearer(token))
    assert got.status_code == 200 and got.json()["id"] == job_id and got.headers["retry-after"]


def test_polling_reads_in_a_thread_when_the_inline_read_would_wait(
    client: TestClient, token: str, job_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On SQLite the read runs on the event loop (Database.fetch_one(inline=True)); with its
    connection in use it goes to a thread, and the answer is the same; on PostgreSQL it always
    goes to a thread."""
    hops: list[Any] = []
    real = evaluations.run_in_threadpool

    async def counted(func: Any, *args: Any) -> Any:
        hops.append(func)
        return await real(func, *args)

    monkeypatch.setattr(evaluations, "run_in_threadpool", counted)
    path = f"/v1/evaluations/{job_id}"
    inline = client.get(path, headers=bearer(token))
    assert inline.status_code == 200 and hops == []
    db: Database = client.app.state.services.db
    with db._inline_lock:  # as another thread's inline read holds it: the loop's thread cannot take it
        threaded = client.get(path, headers=bearer(token))
    assert threaded.status_code == 200 and len(hops) == 1
    assert {k: v for k, v in threaded.json().items() if k != "eta_seconds"} == {
        k: v for k, v in inline.json().items() if k != "eta_seconds"
    }


@pytest.mark.postgres
def test_polling_on_postgresql_reads_in_a_thread(each_db_settings: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.auth import create_key
    from service.main import create_app

    hops: list[Any] = []
    real = evaluations.run_in_threadpool

    async def counted(func: Any, *args: Any) -> Any:
        hops.append(func)
        return await real(func, *args)

    monkeypatch.setattr(evaluations, "run_in_threadpool", counted)
    with TestClient(create_app(each_db_settings)) as client:
        db: Database = client.app.state.services.db
        key, token = create_key(db, "alice")
        job = JobStore(db).enqueue(owner=key.id, payload=make_payload(1))[0]
        assert client.get(f"/v1/evaluations/{job.id}", headers=bearer(token)).status_code == 200
    assert len(hops) == (db.engine.dialect.name != "sqlite")
