"""Per-owner quotas over the API, on SQLite and PostgreSQL: over its quota of unfinished
evaluations or of stored bytes, an API key gets 429 with Retry-After and a problem body, and
another key is not affected."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest

from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer, scenario_json, upload


@pytest.fixture
def open_app(each_db_settings: Settings) -> Iterator[Any]:
    """open_app(**settings) -> (client, alice's token, bob's token), on each database."""
    clients: list[TestClient] = []
    dbs: list[Database] = []

    def open_(**changes: Any) -> tuple[TestClient, str, str]:
        settings = each_db_settings.model_copy(update=changes)
        client = TestClient(create_app(settings))
        client.__enter__()
        clients.append(client)
        db = Database(settings.database_url)
        dbs.append(db)
        return client, create_key(db, "alice")[1], create_key(db, "bob")[1]

    yield open_
    for client in clients:
        client.__exit__(None, None, None)
    for db in dbs:
        db.dispose()


def _submit(client: TestClient, token: str, policy: str, seed: int) -> Any:
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 1, "seed": seed}
    return client.post("/v1/evaluations", json=body, headers=bearer(token))


def test_over_the_pending_jobs_quota_is_429(open_app: Any, policy_bytes: bytes) -> None:
    client, alice, bob = open_app(max_pending_jobs_per_owner=2, quota_retry_after_seconds=7)
    policies = {t: upload(client, t, policy_bytes).json()["id"] for t in (alice, bob)}
    assert [_submit(client, alice, policies[alice], i).status_code for i in range(2)] == [202, 202]
    refused = _submit(client, alice, policies[alice], 2)
    problem = assert_problem(refused, 429)
    assert refused.headers["Retry-After"] == "7"
    assert (
        "2 evaluations queued or running" in problem["detail"]
        and "HARVEST_MAX_PENDING_JOBS_PER_OWNER" in problem["detail"]
    )
    assert _submit(client, bob, policies[bob], 0).status_code == 202  # another key's quota
    first = client.get("/v1/evaluations", headers=bearer(alice)).json()["items"][-1]["id"]
    assert client.post(f"/v1/evaluations/{first}/cancel", headers=bearer(alice)).status_code == 200
    assert _submit(client, alice, policies[alice], 2).status_code == 202  # a slot came free


def test_over_the_stored_bytes_quota_is_429(open_app: Any, policy_bytes: bytes) -> None:
    scenario_bytes = len(json.dumps(PRESETS["paper-4-targets"].model_dump(mode="json")))  # as stored
    client, alice, bob = open_app(
        max_stored_bytes_per_owner=len(policy_bytes) + scenario_bytes + 10, quota_retry_after_seconds=9
    )
    assert upload(client, alice, policy_bytes).status_code == 201
    refused = upload(client, alice, policy_bytes)
    assert assert_problem(refused, 429)["detail"].startswith(f"storing {len(policy_bytes)} more bytes")
    assert refused.headers["Retry-After"] == "9"
    assert client.post("/v1/scenarios", json=scenario_json(), headers=bearer(alice)).status_code == 201  # fits
    again = client.post("/v1/scenarios", json=scenario_json(), headers=bearer(alice))
    assert f"; {len(policy_bytes) + scenario_bytes} used)" in assert_problem(again, 429)["detail"]  # scenarios count
    assert upload(client, bob, policy_bytes).status_code == 201  # another key's quota


def test_an_evaluations_kept_episodes_count_toward_stored_bytes(
    open_app: Any, policy_bytes: bytes, each_db_settings: Settings
) -> None:
    """The per-episode outcomes a worker kept count, each distinct entry once: an identical
    later evaluation adds nothing; another key's are not counted."""
    from workers.config import WorkerSettings
    from workers.episodes import episodes_key
    from workers.store import JobStore
    from workers.worker import Worker

    client, alice, bob = open_app(max_stored_bytes_per_owner=len(policy_bytes) + 1)
    policy = upload(client, alice, policy_bytes).json()["id"]
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "attacks": ["uniform"], "epsilons": [0.05]}
    db = Database(each_db_settings.database_url)
    worker = Worker(JobStore(db), WorkerSettings(database_url=each_db_settings.database_url, poll_seconds=0.05))
    jobs = []
    for _ in range(2):  # the second, identical, writes the same entries
        jobs.append(client.post("/v1/evaluations", json={**body, "episodes": 2}, headers=bearer(alice)).json()["id"])
        assert worker.run_once()
    report = client.get(f"/v1/evaluations/{jobs[1]}", headers=bearer(alice)).json()["result"]
    blobs = client.app.state.services.blobs
    kept = sum(len(blobs.get(episodes_key(report, c))) for c in report["conditions"])
    assert len(report["conditions"]) == 2 and kept > 0
    refused = assert_problem(upload(client, alice, policy_bytes), 429)["detail"]
    assert f"; {len(policy_bytes) + kept} used)" in refused and "per-episode outcomes" in refused
    assert upload(client, bob, policy_bytes).status_code == 201  # alice's episodes are not bob's
    db.dispose()
