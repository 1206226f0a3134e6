"""A job's whole path in one process: submit through the API, a worker runs harvest_core's
evaluate, the API returns the report, which is the command line's report, bit for bit."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, bearer, long_evaluation, scenario_json, upload
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def one_thread() -> Iterator[None]:
    """What every worker process does (and the CLI): multi-threaded reductions may round
    differently, and the report must be the same bits wherever it is computed."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def stack(one_thread: None, each_db_settings: Settings) -> Iterator[tuple[TestClient, str, Worker]]:
    with TestClient(create_app(each_db_settings)) as client:
        db = Database(each_db_settings.database_url)
        token = create_key(db, "flow")[1]
        worker_settings = WorkerSettings(
            database_url=each_db_settings.database_url,
            data_dir=each_db_settings.data_dir,
            lease_seconds=5,
            poll_seconds=0.05,
        )
        yield client, token, Worker(JobStore(db), worker_settings)
        db.dispose()


def _cli_report(tmp_path: Path, policy: bytes, *args: str) -> dict[str, Any]:
    path = tmp_path / "cli-policy.safetensors"
    path.write_bytes(policy)
    out = subprocess.run(
        [sys.executable, "-m", "harvest_cli.main", "evaluate", "--policy", str(path), "--quiet", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return json.loads(out.stdout)


def test_api_report_equals_cli_report(
    stack: tuple[TestClient, str, Worker], policy_bytes: bytes, tmp_path: Path
) -> None:
    client, token, worker = stack
    scenario_id = client.post("/v1/scenarios", json=scenario_json(), headers=bearer(token)).json()["id"]
    policy_id = upload(client, token, policy_bytes).json()["id"]
    request = {
        "scenario": scenario_id,
        "policy": policy_id,
        "attacks": ["uniform"],
        "epsilons": [0.05],
        "episodes": 6,
        "seed": 3,
    }
    job = client.post("/v1/evaluations", json=request, headers=bearer(token)).json()
    assert worker.run_once()
    done = client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token)).json()
    assert done["status"] == "succeeded", done["error"]
    assert done["progress"] == 1.0 and done["attempts"] == 1 and done["error"] is None
    report = done["result"]
    assert [(c["attack"], c["epsilon"]) for c in report["conditions"]] == [("none", 0.0), ("uniform", 0.05)]
    assert report["policy_sha256"] == done["policy_sha256"] and report["scenario_sha256"] == done["scenario_sha256"]
    cli = _cli_report(
        tmp_path,
        policy_bytes,
        "--scenario",
        "preset:paper-4-targets",
        "--attack",
        "uniform",
        "--epsilon",
        "0.05",
        "--episodes",
        "6",
        "--seed",
        "3",
    )
    assert report == cli


def test_cancel_stops_a_real_evaluation(stack: tuple[TestClient, str, Worker], policy_bytes: bytes) -> None:
    client, token, worker = stack
    policy_id = upload(client, token, policy_bytes).json()["id"]
    request = long_evaluation(policy_id)
    job_id = client.post("/v1/evaluations", json=request, headers=bearer(token)).json()["id"]
    thread = threading.Thread(target=worker.run_once)
    thread.start()
    deadline = time.monotonic() + 60
    while client.get(f"/v1/evaluations/{job_id}", headers=bearer(token)).json()["progress"] <= 0:
        assert time.monotonic() < deadline, "the evaluation never reported progress"
        time.sleep(0.1)
    response = client.post(f"/v1/evaluations/{job_id}/cancel", headers=bearer(token))
    assert response.status_code == 202
    thread.join(timeout=60)
    assert not thread.is_alive()
    final = client.get(f"/v1/evaluations/{job_id}", headers=bearer(token)).json()
    # Stopped part of the way (long_evaluation runs for minutes): cancelled, without a report.
    assert final["status"] == "cancelled" and final["result"] is None and final["progress"] < 1


def test_bad_attack_settings_are_refused_at_submission(
    stack: tuple[TestClient, str, Worker], policy_bytes: bytes
) -> None:
    client, token, _ = stack
    policy_id = upload(client, token, policy_bytes).json()["id"]
    request = {
        "scenario": "preset:paper-4-targets",
        "policy": policy_id,
        "attacks": ["uniform"],
        "epsilons": [0.05],
        "episodes": 2,
        "attack_settings": {"uniform": {"no_such_setting": 1}},
    }
    response = client.post("/v1/evaluations", json=request, headers=bearer(token))
    assert response.status_code == 422
    assert response.headers["content-type"].startswith("application/problem+json")
    assert "no_such_setting" in response.json()["detail"]


def test_kl_on_a_policy_without_log_std_is_refused_at_submission(
    stack: tuple[TestClient, str, Worker], policy_bytes: bytes
) -> None:
    client, token, worker = stack
    policy_id = upload(client, token, policy_bytes).json()["id"]
    # KL needs the bundle's log_std, which this policy has not: the core says so once it is
    # given the bundle, so the request is a 422 rather than a job that fails later.
    request = {
        "scenario": "preset:paper-4-targets",
        "policy": policy_id,
        "attacks": ["pgd"],
        "epsilons": [0.05],
        "episodes": 2,
        "attack_settings": {"pgd": {"divergence": "kl"}},
    }
    response = client.post("/v1/evaluations", json=request, headers=bearer(token))
    assert response.status_code == 422, response.text
    body = response.json()
    assert "log_std" in body["detail"] and [e["field"] for e in body["errors"]] == ["body.policy"]
    assert client.get("/v1/evaluations", headers=bearer(token)).json()["items"] == []
    assert not worker.run_once()  # nothing was queued


def test_critic_attack_on_a_policy_without_critic_is_refused_at_submission(
    stack: tuple[TestClient, str, Worker], policy_bytes: bytes
) -> None:
    client, token, worker = stack
    policy_id = upload(client, token, policy_bytes).json()["id"]  # init_bundle: no critic tensors
    request = {
        "scenario": "preset:paper-4-targets",
        "policy": policy_id,
        "attacks": ["critic"],
        "epsilons": [0.05],
        "episodes": 2,
    }
    response = client.post("/v1/evaluations", json=request, headers=bearer(token))
    assert response.status_code == 422, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert "critic" in body["detail"] and [e["field"] for e in body["errors"]] == ["body.policy"]
    assert not worker.run_once()  # nothing was queued


def test_radius_through_the_api(stack: tuple[TestClient, str, Worker], policy_bytes: bytes) -> None:
    client, token, worker = stack
    policy_id = upload(client, token, policy_bytes).json()["id"]
    bad = {"scenario": "preset:paper-4-targets", "policy": policy_id, "episodes": 1, "radius": {"attack": "none"}}
    response = client.post("/v1/evaluations", json=bad, headers=bearer(token))
    assert response.status_code == 422 and [e["field"] for e in response.json()["errors"]] == ["body.radius.attack"], (
        response.text
    )
    request = {**bad, "radius": {"attack": "uniform", "max_epsilon": 0.1, "tolerance": 0.05, "max_shift": 0.01}}
    response = client.post("/v1/evaluations", json=request, headers=bearer(token))
    assert response.status_code == 202, response.text
    assert worker.run_once()
    result = client.get(response.headers["location"], headers=bearer(token)).json()["result"]
    radius = result["robustness_radius"]
    assert radius["attack"] == "uniform" and radius["certified_max_shift"] == 0.01 and len(radius["probes"]) >= 1


def test_stopping_the_worker_releases_a_real_evaluation(
    stack: tuple[TestClient, str, Worker], policy_bytes: bytes
) -> None:
    """SIGTERM's path through harvest_core: the worker stops, should_cancel answers True, the
    core stops the evaluation and the worker gives the job back to the queue."""
    client, token, worker = stack
    worker.settings = worker.settings.model_copy(update={"grace_seconds": 0.0})
    policy_id = upload(client, token, policy_bytes).json()["id"]
    request = long_evaluation(policy_id)
    job_id = client.post("/v1/evaluations", json=request, headers=bearer(token)).json()["id"]
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    deadline = time.monotonic() + 60
    while client.get(f"/v1/evaluations/{job_id}", headers=bearer(token)).json()["progress"] <= 0:
        assert time.monotonic() < deadline, "the evaluation never reported progress"
        time.sleep(0.1)
    worker.request_stop()  # what SIGTERM does
    thread.join(timeout=60)  # long_evaluation runs for minutes: it stopped, it did not finish
    assert not thread.is_alive()
    job = client.get(f"/v1/evaluations/{job_id}", headers=bearer(token)).json()
    assert (job["status"], job["attempts"], job["result"], job["error"]) == ("queued", 0, None, None)
