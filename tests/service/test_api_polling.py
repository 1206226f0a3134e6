"""GET /v1/evaluations/{id}, the most polled route: one dependency resolves its caller (with the
same 401s and 404s as every /v1 route), its read runs on the event loop where it cannot wait, in
a thread otherwise, and a report stored as Report serialises it is returned as it is
(docs/benchmarks.md, API)."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
from sqlalchemy import update

import service.routes.evaluations as evaluations
from harvest_core.evaluation.report import CI_METHOD, Report, report_format
from harvest_store.db import Database
from harvest_store.tables import jobs
from service.auth import authenticate
from service.views import public_of
from tests.service.api_helpers import TestClient, assert_problem, bearer
from tests.workers.fake_jobs import gated_report
from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus, ReportText
from workers.store import JobStore
from workers.worker import report_text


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


def _count_thread_hops(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The functions the GET route hands to its threadpool, in order, from now on."""
    hops: list[Any] = []
    real = evaluations.run_in_threadpool

    async def counted(func: Any, *args: Any) -> Any:
        hops.append(func)
        return await real(func, *args)

    monkeypatch.setattr(evaluations, "run_in_threadpool", counted)
    return hops


def test_polling_reads_in_a_thread_when_the_inline_read_would_wait(
    client: TestClient, token: str, job_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On SQLite the read runs on the event loop (Database.fetch_one(inline=True)); with its
    connection in use it goes to a thread, and the answer is the same; on PostgreSQL it always
    goes to a thread."""
    hops = _count_thread_hops(monkeypatch)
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

    hops = _count_thread_hops(monkeypatch)
    with TestClient(create_app(each_db_settings)) as client:
        db: Database = client.app.state.services.db
        key, token = create_key(db, "alice")
        job = JobStore(db).enqueue(owner=key.id, payload=make_payload(1))[0]
        assert client.get(f"/v1/evaluations/{job.id}", headers=bearer(token)).status_code == 200
    assert len(hops) == (db.engine.dialect.name != "sqlite")


def _succeed(db: Database, job_id: str, result: Any) -> None:
    store = JobStore(db)
    claim = store.claim("w", 30)
    assert claim is not None and claim.job.id == job_id
    assert store.finish(job_id, claim.lease_token, JobStatus.SUCCEEDED, result=result)


@pytest.mark.parametrize("passed", [None, True, False])
def test_a_report_stored_as_report_serialises_it_is_returned_as_it_is(
    client: TestClient, token: str, db: Database, job_id: str, monkeypatch: pytest.MonkeyPatch, passed: bool | None
) -> None:
    """The worker stored the report as Report serialises it (workers.worker.report_text): the
    body is, byte for byte, what validating and serialising it would give, and neither is done."""
    stored = report_text(gated_report(passed))
    assert isinstance(stored, ReportText)
    _succeed(db, job_id, stored)
    owner = authenticate(db, token)
    job, text = JobStore(db).get_with_result_json(owner or "", job_id) or (None, None)
    assert job is not None and job.result_format == report_format()
    untagged = dataclasses.replace(job, result_format=None, gate_passed=None)
    expected = public_of(untagged, result_json=text).model_dump_json(by_alias=True)

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the stored report was validated again")

    monkeypatch.setattr(Report, "model_validate_json", refuse)
    monkeypatch.setattr(Report, "model_validate", refuse)
    got = client.get(f"/v1/evaluations/{job_id}", headers=bearer(token))
    assert got.status_code == 200 and got.headers["content-type"] == "application/json"
    assert got.text == expected and "retry-after" not in got.headers
    assert got.json()["verdict"] == {None: "none", True: "passed", False: "failed"}[passed]


@pytest.mark.parametrize("result_format", [None, "report-from-another-harvest"])
def test_a_report_stored_otherwise_is_validated(
    client: TestClient,
    token: str,
    db: Database,
    job_id: str,
    monkeypatch: pytest.MonkeyPatch,
    result_format: str | None,
) -> None:
    """Rows from before (no tag; the worker's dict as json.dumps wrote it) and rows tagged by a
    harvest whose Report differs: validated from their text and serialised anew, as before."""
    report = gated_report(True)
    _succeed(db, job_id, report if result_format is None else report_text(report))
    if result_format is not None:
        with db.write() as conn:
            conn.execute(update(jobs).where(jobs.c.id == job_id).values(result_format=result_format))
    owner = authenticate(db, token)
    done = JobStore(db).get(owner or "", job_id)
    assert done is not None and done.result_format == result_format
    expected = public_of(done).model_dump_json(by_alias=True)
    validated: list[str] = []
    real = Report.model_validate_json

    def spy(text: str) -> Report:
        validated.append(text)
        return real(text)

    monkeypatch.setattr(Report, "model_validate_json", spy)
    got = client.get(f"/v1/evaluations/{job_id}", headers=bearer(token))
    assert got.status_code == 200 and got.text == expected and len(validated) == 1
    assert got.json()["result"]["ci_method"] == CI_METHOD and "extra" not in got.json()["result"]  # as Report says
