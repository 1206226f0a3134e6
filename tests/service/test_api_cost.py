"""Issue 15 item 3 at the API: the cost model's limit at submission, the job's estimate and ETA."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from harvest_core.evaluation.cost import estimate_request
from harvest_core.evaluation.evaluate import check_request
from harvest_core.policies.bundle import read_bundle
from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from service.auth import create_key
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer, make_settings, upload
from workers.jobs import JobStatus


def _submit(client: Any, token: str, body: dict[str, Any]) -> Any:
    return client.post("/v1/evaluations", json=body, headers=bearer(token))


def test_the_cost_limit_refuses_what_the_cost_model_prices_over_it_and_the_job_shows_the_estimate(
    tmp_path: Path, policy_bytes: bytes
) -> None:
    body = {"scenario": "preset:paper-4-targets", "attacks": ["uniform"], "epsilons": [0.01, 0.02], "episodes": 10}
    expected, _ = estimate_request(
        PRESETS["paper-4-targets"], check_request(["uniform"], [0.01, 0.02]), read_bundle(policy_bytes), 10
    )
    # The limit just above the estimate: accepted; 20 times the episodes: over it.
    settings = make_settings(tmp_path, max_estimated_seconds=expected.seconds * 1.0001)
    with TestClient(create_app(settings)) as client:
        token = create_key(Database(settings.database_url), "x")[1]
        policy = upload(client, token, policy_bytes).json()["id"]
        accepted = _submit(client, token, body | {"policy": policy})
        assert accepted.status_code == 202
        job = accepted.json()
        assert job["estimated_seconds"] == pytest.approx(expected.seconds) and job["eta_seconds"] == pytest.approx(
            expected.seconds
        )
        shown = client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token)).json()
        listed = client.get("/v1/evaluations", headers=bearer(token)).json()["items"][0]
        assert shown["estimated_seconds"] == listed["estimated_seconds"] == job["estimated_seconds"]
        assert listed["eta_seconds"] == pytest.approx(expected.seconds)  # queued: all of it is still to run
        problem = assert_problem(_submit(client, token, body | {"policy": policy, "episodes": 200}), 422)
        assert (
            "estimated" in problem["detail"]
            and "over this server's limit of" in problem["detail"]
            and "fewer episodes" in problem["detail"]
        )
        assert problem["errors"][0]["type"] == "limit_exceeded" and problem["errors"][0]["field"] == "body.episodes"
        heavy = body | {
            "policy": policy,
            "attacks": ["optimal"],
            "epsilons": [0.05],
            "attack_settings": {"optimal": {"generations": 2000, "population": 512}},
        }
        problem = assert_problem(_submit(client, token, heavy), 422)
        assert problem["errors"][0]["field"] == "body.attack_settings" and "generations" in problem["detail"]


def test_the_eta_follows_the_job(tmp_path: Path, policy_bytes: bytes) -> None:
    settings = make_settings(tmp_path)
    with TestClient(create_app(settings)) as client:
        token = create_key(Database(settings.database_url), "x")[1]
        policy = upload(client, token, policy_bytes).json()["id"]
        job = _submit(client, token, {"scenario": "preset:paper-4-targets", "policy": policy}).json()
        estimated = job["estimated_seconds"]
        assert estimated > 0 and job["eta_seconds"] == estimated  # queued: all of it is still to run

        def shown() -> dict[str, Any]:
            return client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token)).json()

        store = client.app.state.services.store
        claim = store.claim("w1", 60.0)
        assert claim is not None and claim.job.id == job["id"]
        # Running without progress: the estimate less the time since it started (a test's
        # few seconds at most); with progress, elapsed x (1 - p) / p, whatever the estimate.
        assert estimated - 60 < shown()["eta_seconds"] <= estimated
        store.set_progress(job["id"], claim.lease_token, 0.5)
        assert 0 <= shown()["eta_seconds"] < 60
        store.finish(job["id"], claim.lease_token, JobStatus.FAILED, error="x")
        assert shown()["eta_seconds"] is None and shown()["estimated_seconds"] == estimated
