"""Issue 28's smaller points: the dashboard's errors are pages, a sign-in from an action leads back
to a page, every response carries the browser security headers, duplicate JSON keys and policies
beyond float32's reach are refused, and the OpenAPI document states the attack names and the
deployment limits the server enforces."""

from __future__ import annotations

import pytest

from harvest_core.attacks import ATTACK_NAMES
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.security_headers import CONTENT_SECURITY_POLICY, SECURITY_HEADERS
from tests.conftest import HOSTILE, _Parts
from tests.service.api_helpers import TestClient, assert_problem, bearer, upload


def _signed_in(client: TestClient, db: Database) -> None:
    token = create_key(db, "alice")[1]
    assert client.post("/ui/signin", data={"api_key": token}, follow_redirects=False).status_code == 303


def _is_page(response, status: int) -> None:  # type: ignore[no-untyped-def]
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("text/html"), response.headers["content-type"]
    assert "<html" in response.text.lower()


def test_dashboard_errors_are_pages(client: TestClient, db: Database) -> None:
    _is_page(client.post("/ui/signin", data={"api_key": "k" * 300}), 401)
    _signed_in(client, db)
    _is_page(client.get("/ui/evaluations/ev_x?attacked=abc"), 422)
    malformed = client.post(
        "/ui/policies",
        content=b"--b\r\nContent-Disposition: form-data\r\n\r\nno name\r\n--b--\r\n",
        headers={"Content-Type": "multipart/form-data; boundary=b"},
    )
    assert malformed.status_code in (400, 403, 422)
    assert malformed.headers["content-type"].startswith("text/html")
    _is_page(client.get("/ui/no-such-page"), 404)
    _is_page(client.get("/ui/signout"), 405)


def test_a_sign_in_asked_by_an_action_leads_back_to_a_page(client: TestClient) -> None:
    for path, back in (
        ("/ui/evaluations/ev_abc/cancel", "/ui/evaluations/ev_abc"),
        ("/ui/policies", "/ui/new"),
        ("/ui/evaluations", "/ui/new"),
    ):
        response = client.post(path, follow_redirects=False)
        assert response.status_code == 303 and response.headers["location"] == f"/ui/signin?next={back}", path


def test_every_response_carries_the_security_headers(client: TestClient, token: str) -> None:
    for response in (
        client.get("/ui/signin"),
        client.get("/ui/static/style.css"),
        client.get("/v1/policies", headers=bearer(token)),
        client.get("/nowhere"),
    ):
        for name, value in SECURITY_HEADERS.items():
            assert response.headers.get(name) == value, (response.url, name)
        on_dashboard = response.url.path.startswith("/ui")
        assert (response.headers.get("content-security-policy") == CONTENT_SECURITY_POLICY) is on_dashboard


def test_duplicate_json_keys_are_refused(client: TestClient, token: str) -> None:
    body = b'{"scenario": "preset:paper-4-targets", "policy": "po_x", "episodes": 1, "episodes": 2}'
    problem = assert_problem(
        client.post("/v1/evaluations", content=body, headers={**bearer(token), "Content-Type": "application/json"}),
        422,
    )
    assert "'episodes' appears twice" in problem["detail"]


@pytest.mark.parametrize(
    ("case", "tensor"),
    [
        ("weight_1.7e308", "actor.0.weight"),
        ("bias_minus_1.7e308", "actor.1.bias"),
        ("obs_scale_denormal_f32", "obs_scale"),
        ("log_std_minus_1e300", "log_std"),
    ],
)
def test_a_policy_beyond_float32s_reach_is_refused_at_upload_naming_the_tensor(
    client: TestClient, token: str, tmp_path, case: str, tensor: str
) -> None:
    data = HOSTILE[case][1](_Parts(tmp_path / "marker"))
    problem = assert_problem(upload(client, token, data), 422)
    assert f"'{tensor}'" in problem["detail"] and problem["errors"][0]["field"] == "body.file"


def test_the_document_states_attack_names_and_deployment_limits(client: TestClient) -> None:
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    create, scenario = schemas["EvaluationCreate"]["properties"], schemas["Scenario"]["properties"]
    assert create["attacks"]["items"]["enum"] == list(ATTACK_NAMES)
    assert schemas["RadiusSpec"]["properties"]["attack"]["enum"] == [a for a in ATTACK_NAMES if a != "none"]
    defaults = Settings.model_fields
    assert create["episodes"]["maximum"] == defaults["max_episodes"].default
    assert create["epsilons"]["maxItems"] == defaults["max_epsilons"].default
    assert create["epsilons"]["items"]["maximum"] == defaults["max_epsilon"].default
    assert scenario["targets"]["maxItems"] == defaults["max_targets"].default
    assert scenario["agents"]["maxItems"] == defaults["max_agents"].default
    assert scenario["max_steps"]["maximum"] == defaults["max_steps"].default
