"""Typed results (issue 11): the report, the gate and the verdict as the OpenAPI document
types them, and GET /v1/evaluations/{id}/junit. Jobs run in this process (Worker.run_once)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema_rs
import pytest

from harvest_core.evaluation.junit import junit_xml
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer, upload
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker

REPO = Path(__file__).resolve().parents[2]
LENIENT = {"max_degradation": 10.0, "min_completion_rate": 0.0}
STRICT = {"max_ect": 0.001}  # no policy completes in a thousandth of a time unit


@pytest.fixture
def stack(each_db_settings: Settings) -> Iterator[tuple[TestClient, str, Worker]]:
    settings = each_db_settings
    with TestClient(create_app(settings)) as client:
        db = Database(settings.database_url)
        token = create_key(db, "typed")[1]
        ws = WorkerSettings(
            database_url=settings.database_url, data_dir=settings.data_dir, lease_seconds=5, poll_seconds=0.05
        )
        yield client, token, Worker(JobStore(db), ws)
        db.dispose()


def _run(client: TestClient, token: str, worker: Worker, policy: str, gate: dict[str, Any] | None) -> dict[str, Any]:
    body = {
        "scenario": "preset:paper-4-targets",
        "policy": policy,
        "attacks": ["uniform"],
        "epsilons": [0.05],
        "episodes": 2,
        "gate": gate,
    }
    job = client.post("/v1/evaluations", json=body, headers=bearer(token)).json()
    assert job["verdict"] == "none"  # queued: no report yet
    assert worker.run_once()
    return client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token)).json()


def _validator(name: str) -> Any:
    doc = json.loads((REPO / "openapi" / "openapi.json").read_text())
    return jsonschema_rs.Draft202012Validator({"$ref": f"#/components/schemas/{name}", "components": doc["components"]})


def test_verdict_junit_and_typed_result(stack: tuple[TestClient, str, Worker], policy_bytes: bytes) -> None:
    client, token, worker = stack
    policy = upload(client, token, policy_bytes).json()["id"]
    passed = _run(client, token, worker, policy, LENIENT)
    failed = _run(client, token, worker, policy, STRICT)
    ungated = _run(client, token, worker, policy, None)
    assert [j["status"] for j in (passed, failed, ungated)] == ["succeeded"] * 3
    assert (passed["verdict"], failed["verdict"], ungated["verdict"]) == ("passed", "failed", "none")
    # The job's gate is the GateSpec with its defaults filled in.
    # Only the threshold given applies: no default degradation or completion check is added.
    given = {k: v for k, v in failed["gate"].items() if v is not None}
    assert given == {"max_ect": 0.001, "use_ci_bound": True}

    # The list has the same verdicts, without loading the reports.
    listed = client.get("/v1/evaluations", headers=bearer(token)).json()
    assert [i["verdict"] for i in listed["items"]] == ["none", "failed", "passed"]

    # Both documents validate against the committed OpenAPI schemas (result typed as Report).
    whole, page = _validator("EvaluationPublic"), _validator("Page_EvaluationSummary_")
    for job in (passed, failed, ungated):
        whole.validate(job)
    page.validate(listed)
    assert not _validator("Report").is_valid({"conditions": "free-form"})

    # JUnit: the bytes the CLI writes for the same report.
    response = client.get(f"/v1/evaluations/{failed['id']}/junit", headers=bearer(token))
    assert response.status_code == 200 and response.headers["content-type"].startswith("application/xml")
    assert response.content == junit_xml(failed["result"])
    assert b"<failure" in response.content
    assert b"<failure" not in client.get(f"/v1/evaluations/{passed['id']}/junit", headers=bearer(token)).content
    assert (
        "without a gate"
        in assert_problem(client.get(f"/v1/evaluations/{ungated['id']}/junit", headers=bearer(token)), 409)["detail"]
    )


def test_junit_before_success_and_across_owners(
    client: TestClient, token: str, other_token: str, policy_bytes: bytes
) -> None:
    policy = upload(client, token, policy_bytes).json()["id"]
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 2, "gate": LENIENT}
    job = client.post("/v1/evaluations", json=body, headers=bearer(token)).json()
    assert (
        "queued"
        in assert_problem(client.get(f"/v1/evaluations/{job['id']}/junit", headers=bearer(token)), 409)["detail"]
    )
    assert_problem(client.get(f"/v1/evaluations/{job['id']}/junit", headers=bearer(other_token)), 404)
    assert_problem(client.get("/v1/evaluations/nope/junit", headers=bearer(token)), 404)
    assert_problem(client.get(f"/v1/evaluations/{job['id']}/junit"), 401)
