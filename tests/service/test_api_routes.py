"""Each route: success, 401 without a valid token, 404 across owners, 4xx problem+json."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import func, select

from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from harvest_store.tables import policy_blobs
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import (
    TestClient,
    assert_problem,
    bearer,
    make_settings,
    scenario_json,
    upload,
)

V1_ROUTES = [
    ("GET", "/v1/presets"),
    ("GET", "/v1/presets/paper-4-targets"),
    ("POST", "/v1/scenarios"),
    ("GET", "/v1/scenarios"),
    ("GET", "/v1/scenarios/sc_000000000000000000000000"),
    ("POST", "/v1/policies"),
    ("GET", "/v1/policies"),
    ("GET", "/v1/policies/po_000000000000000000000000"),
    ("POST", "/v1/evaluations"),
    ("GET", "/v1/evaluations"),
    ("GET", "/v1/evaluations/ev_000000000000000000000000"),
    ("POST", "/v1/evaluations/ev_000000000000000000000000/cancel"),
    ("GET", "/v1/evaluations/ev_000000000000000000000000/junit"),
    ("GET", "/v1/evaluations/ev_000000000000000000000000/episodes.csv"),
]


@pytest.mark.parametrize(("method", "path"), V1_ROUTES)
@pytest.mark.parametrize("auth", [None, "Bearer hvst_not-a-real-token", "Basic dXNlcjpwYXNz", "Bearer"])
def test_every_v1_route_needs_a_valid_token(client: Any, method: str, path: str, auth: str | None) -> None:
    headers = {} if auth is None else {"Authorization": auth}
    response = client.request(method, path, headers=headers)
    assert_problem(response, 401)
    assert response.headers["www-authenticate"].startswith("Bearer")


def test_a_revoked_key_stops_working_within_the_cache_time(tmp_path: Any) -> None:
    from service.auth import revoke_key

    now = [1000.0]
    settings = make_settings(tmp_path, auth_cache_seconds=30)
    with TestClient(create_app(settings)) as client:
        client.app.state.services.tokens.clock = lambda: now[0]  # the cache's clock, moved by hand
        db = Database(settings.database_url)
        key, token = create_key(db, "soon revoked")
        assert client.get("/v1/presets", headers=bearer(token)).status_code == 200  # now cached
        assert revoke_key(db, key.id)
        now[0] += 29.9
        assert client.get("/v1/presets", headers=bearer(token)).status_code == 200  # still cached: the bound
        now[0] += 0.2
        response = client.get("/v1/presets", headers=bearer(token))
        assert_problem(response, 401)
        assert 'error="invalid_token"' in response.headers["www-authenticate"]
        db.dispose()


def test_revoking_twice_keeps_the_first_time_and_an_unknown_key_is_false(each_db_settings: Settings) -> None:
    from service.auth import list_keys, revoke_key
    from service.migrate import upgrade

    upgrade(each_db_settings.database_url)
    db = Database(each_db_settings.database_url)
    key, _ = create_key(db, "twice")
    assert revoke_key(db, key.id)
    first = next(k.revoked_at for k in list_keys(db) if k.id == key.id)
    assert first is not None
    assert revoke_key(db, key.id)  # still True: the key exists
    assert next(k.revoked_at for k in list_keys(db) if k.id == key.id) == first
    assert not revoke_key(db, "key_nope")
    db.dispose()


def test_health_ready_metrics(client: Any) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready", "database": "ok", "live_workers": 0}
    assert_problem(client.get("/metrics"), 404)  # off without HARVEST_METRICS_TOKEN (test_metrics.py)


def test_presets(client: Any, token: str) -> None:
    listed = client.get("/v1/presets", headers=bearer(token)).json()
    assert [p["name"] for p in listed] == sorted(PRESETS) and {"paper-4-targets", "paper-5-targets"} <= set(PRESETS)
    one = client.get("/v1/presets/paper-5-targets", headers=bearer(token)).json()
    assert one["ref"] == "preset:paper-5-targets" and len(one["scenario"]["targets"]) == 5
    assert "paper-4-targets" in assert_problem(client.get("/v1/presets/nope", headers=bearer(token)), 404)["detail"]


def test_scenarios_create_get_list(client: Any, token: str, other_token: str) -> None:
    from harvest_core.sim.scenario import PRESETS, scenario_sha256

    created = client.post("/v1/scenarios", json=scenario_json(), headers=bearer(token))
    assert created.status_code == 201
    body = created.json()
    assert created.headers["location"] == f"/v1/scenarios/{body['id']}"
    assert body["sha256"] == scenario_sha256(PRESETS["paper-4-targets"])
    assert body["scenario"] == scenario_json()
    assert client.get(f"/v1/scenarios/{body['id']}", headers=bearer(token)).json() == body
    assert_problem(client.get(f"/v1/scenarios/{body['id']}", headers=bearer(other_token)), 404)
    assert_problem(client.get("/v1/scenarios/../etc/passwd", headers=bearer(token)), 404)
    assert client.get("/v1/scenarios", headers=bearer(other_token)).json() == {"items": [], "next_cursor": None}
    second = client.post("/v1/scenarios", json=scenario_json("paper-5-targets"), headers=bearer(token)).json()
    page1 = client.get("/v1/scenarios?limit=1", headers=bearer(token)).json()
    assert [s["id"] for s in page1["items"]] == [second["id"]] and page1["next_cursor"]
    page2 = client.get(f"/v1/scenarios?limit=1&cursor={page1['next_cursor']}", headers=bearer(token)).json()
    assert [s["id"] for s in page2["items"]] == [body["id"]] and page2["next_cursor"] is None


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"height": 0}, "body.height"),
        ({"targets": [{"position": [1, 1], "data": 1, "bandwidth": -1, "k": 1}]}, "body.targets[0].bandwidth"),
        ({"max_steps": 2.5}, "body.max_steps"),
        ({"agents": []}, "body.agents"),
        ({"colour": "red"}, "body.colour"),
    ],
)
def test_invalid_scenarios_name_the_field(client: Any, token: str, change: dict[str, Any], field: str) -> None:
    body = assert_problem(client.post("/v1/scenarios", json=scenario_json() | change, headers=bearer(token)), 422)
    assert field in [e["field"] for e in body["errors"]]
    assert field in body["detail"]


def test_scenario_limits(tmp_path: Any) -> None:

    settings = make_settings(tmp_path, max_agents=2, max_steps=50)
    with TestClient(create_app(settings)) as client:
        token = create_key(Database(settings.database_url), "x")[1]
        body = assert_problem(client.post("/v1/scenarios", json=scenario_json(), headers=bearer(token)), 422)
        assert {e["field"] for e in body["errors"]} == {"body.agents", "body.max_steps"}


def test_policies_upload_get_list(
    client: Any, token: str, other_token: str, policy_bytes: bytes, settings: Any
) -> None:
    import hashlib

    response = upload(client, token, policy_bytes)
    assert response.status_code == 201, response.text
    body = response.json()
    sha = hashlib.sha256(policy_bytes).hexdigest()
    assert body["sha256"] == sha and body["size_bytes"] == len(policy_bytes) and body["filename"] == "p.safetensors"
    assert body["manifest"] == {
        "format_version": 1,
        "n_agents": 3,
        "n_targets": 4,
        "hidden": [64, 64],
        "activation": "tanh",
        "action_head": "polar_clip",
    }
    assert client.app.state.services.blobs.get(sha) == policy_bytes  # content-addressed, in the database
    assert response.headers["location"] == f"/v1/policies/{body['id']}"
    assert client.get(f"/v1/policies/{body['id']}", headers=bearer(token)).json() == body
    assert_problem(client.get(f"/v1/policies/{body['id']}", headers=bearer(other_token)), 404)
    assert [p["id"] for p in client.get("/v1/policies", headers=bearer(token)).json()["items"]] == [body["id"]]
    assert client.get("/v1/policies", headers=bearer(other_token)).json()["items"] == []


def test_invalid_policies_are_refused(client: Any, token: str, policy_bytes: bytes, settings: Any) -> None:
    assert "safetensors" in assert_problem(upload(client, token, b"\x00" * 64), 422)["detail"]
    # A valid container with a broken tensor: flip the last bytes into NaNs.
    broken = policy_bytes[:-4] + b"\xff\xff\xff\x7f"
    assert_problem(upload(client, token, broken), 422)
    missing = client.post("/v1/policies", files={"other": ("x", b"abc")}, headers=bearer(token))
    assert assert_problem(missing, 422)["errors"][0]["field"] == "body.file"
    assert_problem(client.post("/v1/policies", json={"file": "x"}, headers=bearer(token)), 415)
    bad_multipart = client.post(
        "/v1/policies",
        content=b"--zz\r\nbroken",
        headers={**bearer(token), "Content-Type": "multipart/form-data; boundary=zz"},
    )
    assert bad_multipart.status_code in (400, 422)
    assert_problem(bad_multipart, bad_multipart.status_code)
    with client.app.state.services.db.read() as conn:  # nothing stored for refused uploads
        assert conn.execute(select(func.count()).select_from(policy_blobs)).scalar_one() == 0
