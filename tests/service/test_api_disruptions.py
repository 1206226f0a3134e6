"""Disruptions (SPEC §6b) through the API: each bad request a 422 naming its field, the attack
names in the OpenAPI document from the registry, a good one queued with its own epsilons."""

from __future__ import annotations

from typing import Any

import pytest

from harvest_core.attacks import ATTACK_NAMES
from tests.service.api_helpers import assert_problem, bearer, upload

P4 = "preset:paper-4-targets"


@pytest.fixture
def policy_id(client: Any, token: str, policy_bytes: bytes) -> str:
    return upload(client, token, policy_bytes).json()["id"]


def _submit(client: Any, token: str, body: dict[str, Any]) -> Any:
    return client.post("/v1/evaluations", json={"scenario": P4} | body, headers=bearer(token))


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"attacks": ["delay"], "attack_epsilons": {"delay": [1.5]}}, "body.attack_epsilons.delay[0]"),
        ({"attacks": ["delay"], "attack_epsilons": {"delay": [0]}}, "body.attack_epsilons.delay[0]"),
        ({"attacks": ["dropout"], "epsilons": [1]}, "body.epsilons[0]"),
        ({"attacks": ["environment-uniform"], "epsilons": [1]}, "body.epsilons[0]"),
        ({"attacks": ["failure"], "epsilons": [0]}, "body.epsilons[0]"),
        ({"attacks": ["failure"], "attack_epsilons": {"failure": [1.5]}}, "body.attack_epsilons.failure[0]"),
        (
            {
                "attacks": ["environment-worst"],
                "epsilons": [0.1],
                "attack_settings": {"environment-worst": {"parameters": ["wind"]}},
            },
            "body.attack_settings.environment-worst.parameters[0]",
        ),
        (
            {"attacks": ["pgd"], "epsilons": [0.1], "attack_settings": {"pgd": {"components": "agent:3"}}},
            "body.attack_settings.pgd.components",
        ),
        (
            {
                "attacks": ["delay"],
                "attack_epsilons": {"delay": [1]},
                "attack_settings": {"delay": {"components": "data"}},
            },
            "body.attack_settings.delay.components",
        ),
        ({"attacks": ["uniform"], "epsilons": [0.1], "attack_epsilons": {"delay": [1]}}, "body.attack_epsilons.delay"),
    ],
)
def test_a_bad_disruption_request_is_a_422_naming_the_field(
    client: Any, token: str, policy_id: str, change: dict[str, Any], field: str
) -> None:
    body = assert_problem(_submit(client, token, {"policy": policy_id} | change), 422)
    assert [e["field"] for e in body["errors"]] == [field], body


def test_a_disruption_request_with_its_own_epsilons_is_queued(client: Any, token: str, policy_id: str) -> None:
    body = {"policy": policy_id, "attacks": ["uniform", "delay", "failure"], "epsilons": [0.05]}
    body["attack_epsilons"] = {"delay": [1, 2], "failure": [0.5]}
    assert _submit(client, token, body).status_code == 202


def test_the_openapi_document_names_every_registered_attack(client: Any) -> None:
    schema = client.get("/openapi.json").json()["components"]["schemas"]
    assert schema["EvaluationCreate"]["properties"]["attacks"]["items"]["enum"] == list(ATTACK_NAMES)
    assert "worst_case" in schema["Condition"]["properties"]


def test_a_disruption_evaluation_runs_end_to_end_and_its_page_shows_it(settings: Any, policy_bytes: bytes) -> None:
    from harvest_store.db import Database
    from service.auth import create_key
    from service.main import create_app
    from tests.service.api_helpers import TestClient
    from workers.config import WorkerSettings
    from workers.store import JobStore
    from workers.worker import Worker

    with TestClient(create_app(settings), base_url="http://testserver") as client:
        db = Database(settings.database_url)
        _, token = create_key(db, "t")
        worker = Worker(
            JobStore(db),
            WorkerSettings(database_url=settings.database_url, data_dir=settings.data_dir, poll_seconds=0.05),
        )
        policy = upload(client, token, policy_bytes).json()["id"]
        body = {"policy": policy, "attacks": ["delay", "failure"], "episodes": 2}
        body["attack_epsilons"] = {"delay": [1], "failure": [0.5]}
        job = _submit(client, token, body).json()
        assert worker.run_once()
        done = client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token)).json()
        assert done["status"] == "succeeded", done
        conditions = {c["attack"]: c for c in done["result"]["conditions"]}
        assert conditions["delay"]["worst_case"]["delay"] == 1
        assert conditions["failure"]["episodes"] == 3 and "agent" in conditions["failure"]["worst_case"]
        signed = client.post("/ui/signin", data={"api_key": token, "next": "/ui/new"}, follow_redirects=False)
        assert signed.status_code == 303
        page = client.get(f"/ui/evaluations/{job['id']}").text
        assert 'id="chart-disruptions"' in page and "1 steps late" not in page
        assert f"agent {conditions['failure']['worst_case']['agent']} stops at step" in page
        db.dispose()
