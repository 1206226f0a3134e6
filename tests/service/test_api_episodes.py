"""GET /v1/evaluations/{id}/episodes.csv: the per-episode outcomes a worker kept, as the core
writes them (the same bytes as evaluate's own tables give), filtered by attack and epsilon,
owner-checked, 409 before success, 404 for a condition the evaluation lacks or episodes not
kept, 422 for a malformed filter; on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from typing import Any

import pytest

from harvest_core.evaluation.episodes import EpisodeTable, episodes_csv
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import read_bundle
from harvest_core.sim.scenario import load_scenario
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer, upload
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker

REQUEST: dict[str, Any] = {
    "scenario": "preset:paper-4-targets",
    "attacks": ["uniform"],
    "epsilons": [0.05, 0.1],
    "episodes": 5,
    "seed": 2,
}


@pytest.fixture
def done(each_db_settings: Settings, policy_bytes: bytes) -> Iterator[tuple[TestClient, str, str, str]]:
    """(client, owner's token, another key's token, a succeeded evaluation's id)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as a worker process runs
    with TestClient(create_app(each_db_settings)) as client:
        db = Database(each_db_settings.database_url)
        token, other = create_key(db, "alice")[1], create_key(db, "bob")[1]
        policy = upload(client, token, policy_bytes).json()["id"]
        job = client.post("/v1/evaluations", json={**REQUEST, "policy": policy}, headers=bearer(token)).json()
        worker = Worker(JobStore(db), WorkerSettings(database_url=each_db_settings.database_url, poll_seconds=0.05))
        assert worker.run_once()
        yield client, token, other, job["id"]
        db.dispose()
    torch.set_num_threads(threads)


def _tables(policy_bytes: bytes) -> list[EpisodeTable]:
    tables: list[EpisodeTable] = []
    request = {k: v for k, v in REQUEST.items() if k != "scenario"}
    evaluate(load_scenario(REQUEST["scenario"]), read_bundle(policy_bytes), **request, on_episodes=tables.append)
    return tables


def _report(policy_bytes: bytes) -> dict[str, Any]:
    request = {k: v for k, v in REQUEST.items() if k != "scenario"}
    return evaluate(load_scenario(REQUEST["scenario"]), read_bundle(policy_bytes), **request)


def test_the_csv_is_the_cores_tables(done: tuple[TestClient, str, str, str], policy_bytes: bytes) -> None:
    client, token, _, job = done
    response = client.get(f"/v1/evaluations/{job}/episodes.csv", headers=bearer(token))
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "text/csv; charset=utf-8"
    assert f'filename="{job}-episodes.csv"' in response.headers["content-disposition"]
    tables = _tables(policy_bytes)
    assert response.text == episodes_csv(tables)
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert len(rows) == 15 and {r["attack"] for r in rows} == {"none", "uniform"}
    one = client.get(
        f"/v1/evaluations/{job}/episodes.csv", params={"attack": "uniform", "epsilon": 0.1}, headers=bearer(token)
    )
    assert one.text == episodes_csv([tables[2]])
    by_attack = client.get(f"/v1/evaluations/{job}/episodes.csv", params={"attack": "uniform"}, headers=bearer(token))
    assert by_attack.text == episodes_csv(tables[1:])
    nominal = client.get(f"/v1/evaluations/{job}/episodes.csv", params={"epsilon": 0}, headers=bearer(token))
    assert nominal.text == episodes_csv(tables[:1])
    # the report is evaluate's without the tables: no per-episode arrays in it
    assert client.get(f"/v1/evaluations/{job}", headers=bearer(token)).json()["result"] == _report(policy_bytes)


def test_bad_and_missing_conditions(done: tuple[TestClient, str, str, str], policy_bytes: bytes) -> None:
    client, token, other, job = done
    path = f"/v1/evaluations/{job}/episodes.csv"
    assert_problem(client.get(path, headers=bearer(other)), 404)  # another key's evaluation
    assert_problem(client.get("/v1/evaluations/ev_000000000000000000000000/episodes.csv", headers=bearer(token)), 404)
    missing = assert_problem(client.get(path, params={"attack": "pgd"}, headers=bearer(token)), 404)
    assert "uniform at epsilon 0.05" in missing["detail"]  # it lists the conditions there are
    assert_problem(client.get(path, params={"attack": "uniform", "epsilon": 0.2}, headers=bearer(token)), 404)
    for query, field in (({"attack": "Not An Attack"}, "query.attack"), ({"epsilon": "x"}, "query.epsilon")):
        body = assert_problem(client.get(path, params=query, headers=bearer(token)), 422)
        assert field in [e["field"] for e in body["errors"]]
    for value in ("nan", "inf", "-1"):
        assert_problem(client.get(path, params={"epsilon": value}, headers=bearer(token)), 422)
    assert client.get(path).status_code == 401


def test_before_success_409_and_episodes_not_kept_404(done: tuple[TestClient, str, str, str]) -> None:
    client, token, _, job = done
    policy = client.get(f"/v1/evaluations/{job}", headers=bearer(token)).json()["policy"]
    queued = client.post("/v1/evaluations", json={**REQUEST, "policy": policy, "seed": 9}, headers=bearer(token))
    assert_problem(client.get(f"/v1/evaluations/{queued.json()['id']}/episodes.csv", headers=bearer(token)), 409)
    # A job whose episodes were not kept (it ran before they were): the stored tables removed.
    from sqlalchemy import delete

    from harvest_store.tables import policy_blobs
    from workers.episodes import episodes_key

    report = client.get(f"/v1/evaluations/{job}", headers=bearer(token)).json()["result"]
    keys = [episodes_key(report, c) for c in report["conditions"]]
    with client.app.state.services.db.write() as conn:
        conn.execute(delete(policy_blobs).where(policy_blobs.c.sha256.in_(keys)))
    gone = assert_problem(client.get(f"/v1/evaluations/{job}/episodes.csv", headers=bearer(token)), 404)
    assert "no per-episode outcomes stored" in gone["detail"]
