"""The evaluation routes: submit, get, list, cancel; each refusal a problem that names its field."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

from harvest_core.sim.scenario import PRESETS
from harvest_store.blobs import policy_path
from harvest_store.db import Database
from harvest_wire.specs import GateSpec
from service.auth import create_key
from service.main import create_app
from tests.service.api_helpers import (
    MINIMAL_REPORT,
    TestClient,
    assert_problem,
    bearer,
    make_settings,
    scenario_json,
    upload,
)
from workers.jobs import JobStatus
from workers.store import JobStore


def _submit(client: Any, token: str, body: dict[str, Any], key: str | None = None) -> Any:
    headers = bearer(token) | ({"Idempotency-Key": key} if key else {})
    return client.post("/v1/evaluations", json=body, headers=headers)


@pytest.fixture
def policy_id(client: Any, token: str, policy_bytes: bytes) -> str:
    return upload(client, token, policy_bytes).json()["id"]


def test_evaluation_submit_get_list(client: Any, token: str, other_token: str, policy_id: str) -> None:
    scenario_id = client.post("/v1/scenarios", json=scenario_json(), headers=bearer(token)).json()["id"]
    request = {
        "scenario": scenario_id,
        "policy": policy_id,
        "attacks": ["uniform"],
        "epsilons": [0.025, 0.05],
        "episodes": 3,
        "seed": 4,
    }
    response = _submit(client, token, request)
    assert response.status_code == 202
    job = response.json()
    assert response.headers["location"] == f"/v1/evaluations/{job['id']}"
    assert response.headers["retry-after"] == "1"
    assert job["status"] == "queued" and job["progress"] == 0 and job["result"] is None
    assert (job["scenario"], job["policy"], job["attacks"], job["epsilons"], job["episodes"], job["seed"]) == (
        scenario_id,
        policy_id,
        ["uniform"],
        [0.025, 0.05],
        3,
        4,
    )
    got = client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token))
    assert got.json() == job and got.headers["retry-after"] == "1"
    assert_problem(client.get(f"/v1/evaluations/{job['id']}", headers=bearer(other_token)), 404)
    preset = _submit(client, token, {"scenario": "preset:paper-4-targets", "policy": policy_id}).json()
    listed = client.get("/v1/evaluations", headers=bearer(token)).json()
    assert [j["id"] for j in listed["items"]] == [preset["id"], job["id"]]
    assert client.get("/v1/evaluations", headers=bearer(other_token)).json()["items"] == []
    by_policy = client.get(f"/v1/evaluations?policy={policy_id}&status=queued&limit=1", headers=bearer(token)).json()
    assert [j["id"] for j in by_policy["items"]] == [preset["id"]] and by_policy["next_cursor"] == preset["id"]
    rest = client.get(
        f"/v1/evaluations?policy={policy_id}&cursor={by_policy['next_cursor']}", headers=bearer(token)
    ).json()
    assert [j["id"] for j in rest["items"]] == [job["id"]]
    assert client.get("/v1/evaluations?status=failed", headers=bearer(token)).json()["items"] == []
    assert_problem(client.get("/v1/evaluations?status=bogus", headers=bearer(token)), 422)
    assert_problem(client.get("/v1/evaluations?cursor=nope", headers=bearer(token)), 422)
    assert_problem(client.get("/v1/evaluations?limit=0", headers=bearer(token)), 422)


def test_evaluation_references_are_per_owner(client: Any, token: str, other_token: str, policy_id: str) -> None:
    assert (
        "policy"
        in assert_problem(
            _submit(client, other_token, {"scenario": "preset:paper-4-targets", "policy": policy_id}), 404
        )["detail"]
    )
    scenario_id = client.post("/v1/scenarios", json=scenario_json(), headers=bearer(token)).json()["id"]
    assert_problem(_submit(client, other_token, {"scenario": scenario_id, "policy": policy_id}), 404)
    unknown = assert_problem(_submit(client, token, {"scenario": "preset:nope", "policy": policy_id}), 404)
    assert unknown["detail"] == "unknown preset 'nope'; known: " + ", ".join(sorted(PRESETS))
    assert [e["field"] for e in unknown["errors"]] == ["body.scenario"]
    assert assert_problem(client.get("/v1/presets/nope", headers=bearer(token)), 404)["detail"] == unknown["detail"]
    assert_problem(_submit(client, token, {"scenario": "sc_0", "policy": policy_id}), 404)


def test_a_submission_is_checked_by_the_core_in_one_pass(
    client: Any, token: str, policy_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.routes import evaluations

    calls = []
    real = evaluations.check_request
    monkeypatch.setattr(evaluations, "check_request", lambda *a, **k: calls.append(a) or real(*a, **k))
    body = {
        "scenario": "preset:paper-4-targets",
        "policy": policy_id,
        "attacks": ["pgd"],
        "epsilons": [0.05],
        "attack_settings": {"pgd": {"steps": 3}},
        "gate": {"max_ect": 500},
        "radius": {"attack": "uniform"},
    }
    assert _submit(client, token, body).status_code == 202
    assert len(calls) == 1


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"attacks": ["telepathy"]}, "unknown attack"),
        ({"attacks": ["uniform"]}, "epsilon"),
        ({"scenario": "preset:paper-5-targets"}, "agents"),
        ({"episodes": 0}, "body.episodes"),
        ({"episodes": 10**6}, "limit"),
        ({"epsilons": [5.0]}, "limit"),
        ({"epsilons": [-0.1]}, "body.epsilons[0]"),
        ({"seed": -1}, "body.seed"),
        ({"gate": {"nonsense": 1}}, "gate"),
        ({"surprise": True}, "body.surprise"),
        ({"policy": None}, "body.policy"),
        # Strict JSON types: nothing is converted (5.0 is an integer: test_json_integers_are_numbers).
        ({"episodes": True}, "body.episodes"),
        ({"episodes": "5"}, "body.episodes"),
        ({"episodes": 5.5}, "body.episodes"),
        ({"seed": 1.5}, "body.seed"),
        ({"seed": False}, "body.seed"),
        ({"seed": "1"}, "body.seed"),
        ({"seed": 2**63}, "body.seed"),
        ({"attacks": ["uniform"], "epsilons": ["0.1"]}, "body.epsilons[0]"),
        ({"attacks": ["uniform"], "epsilons": [True]}, "body.epsilons[0]"),
        ({"attacks": "uniform", "epsilons": [0.1]}, "body.attacks"),
    ],
)
def test_evaluation_bad_requests(client: Any, token: str, policy_id: str, change: dict[str, Any], words: str) -> None:
    body = {"scenario": "preset:paper-4-targets", "policy": policy_id} | change
    assert words in assert_problem(_submit(client, token, body), 422)["detail"]


def test_json_integers_are_numbers(client: Any, token: str, policy_id: str) -> None:
    body = {
        "scenario": "preset:paper-4-targets",
        "policy": policy_id,
        "attacks": ["pgd"],
        "epsilons": [0, 1],
        "gate": {"max_degradation": 1, "max_ect": 500},
        "attack_settings": {"pgd": {"step_size": 1}},
        # JSON Schema's integer is any number without a fraction: the document promises 3.0.
        "episodes": 3.0,
        "seed": 7.0,
    }
    response = _submit(client, token, body)
    assert response.status_code == 202, response.text
    assert response.json()["epsilons"] == [0.0, 1.0]
    assert (response.json()["episodes"], response.json()["seed"]) == (3, 7)


@pytest.mark.parametrize(
    ("change", "field", "detail"),
    [
        (
            {"attacks": ["uniform", "telepathy"], "epsilons": [0.1]},
            "body.attacks[1]",
            "unknown attack 'telepathy'; known: none, uniform, learned, pgd, optimal, critic, action-uniform, "
            "action-optimal, delay, dropout, environment-uniform, environment-worst, failure",
        ),
        ({"attacks": ["uniform"]}, "body.epsilons", "attacks need at least one epsilon (e.g. --epsilon 0.05)"),
        ({"epsilons": [0.1]}, "body.epsilons", "epsilons given but no attack to run them with (e.g. --attack uniform)"),
        (
            {"attacks": ["uniform"], "epsilons": [0.1], "attack_settings": {"pgd": {}}},
            "body.attack_settings.pgd",
            "settings given for attacks not evaluated: pgd",
        ),
        (
            {"attacks": ["pgd"], "epsilons": [0.1], "attack_settings": {"pgd": {"steps": 0}}},
            "body.attack_settings.pgd.steps",
            "settings of attack 'pgd': steps: Input should be greater than or equal to 1",
        ),
        (
            {"gate": {"nonsense": 1}},
            "body.gate.nonsense",
            # Every threshold the gate knows, in its model's order: a new one is listed at once.
            "invalid gate: nonsense: Extra inputs are not permitted (known fields: "
            + ", ".join(GateSpec.model_fields)
            + ")",
        ),
        (
            {"gate": {"min_completion_rate": 2}},
            "body.gate.min_completion_rate",
            "invalid gate: min_completion_rate: Input should be less than or equal to 1",
        ),
        (
            {"scenario": "preset:paper-5-targets"},
            "body.policy",
            "policy is for 3 agents and 4 targets, but scenario 'paper-5-targets' has 3 agents and 5 targets",
        ),
        # Strict JSON types inside the free-form objects too: the core's models convert nothing.
        (
            {"gate": {"max_degradation": "0.1"}},
            "body.gate.max_degradation",
            "invalid gate: max_degradation: Input should be a valid number",
        ),
        (
            {"gate": {"use_ci_bound": 1}},
            "body.gate.use_ci_bound",
            "invalid gate: use_ci_bound: Input should be a valid boolean",
        ),
        (
            {"attacks": ["pgd"], "epsilons": [0.05], "attack_settings": {"pgd": {"steps": "5"}}},
            "body.attack_settings.pgd.steps",
            "settings of attack 'pgd': steps: Input should be a valid integer",
        ),
        (
            {"attacks": ["pgd"], "epsilons": [0.05], "attack_settings": {"pgd": {"random_start": "yes"}}},
            "body.attack_settings.pgd.random_start",
            "settings of attack 'pgd': random_start: Input should be a valid boolean",
        ),
    ],
)
def test_the_cores_refusals_name_the_field(
    client: Any, token: str, policy_id: str, change: dict[str, Any], field: str, detail: str
) -> None:
    body = assert_problem(
        _submit(client, token, {"scenario": "preset:paper-4-targets", "policy": policy_id} | change), 422
    )
    assert [e["field"] for e in body["errors"]] == [field]
    assert body["detail"] == detail
    assert body["errors"][0]["msg"] == body["detail"]  # the core's one line, as it wrote it


def test_a_policy_upload_the_core_refuses_names_the_file(client: Any, token: str) -> None:
    body = assert_problem(upload(client, token, b"\x00" * 64), 422)
    assert [e["field"] for e in body["errors"]] == ["body.file"]


def test_a_policy_file_missing_from_the_blob_store_is_a_503(tmp_path: Path, policy_bytes: bytes) -> None:
    settings = make_settings(tmp_path, blob_store="filesystem")
    with TestClient(create_app(settings)) as client:
        token = create_key(client.app.state.services.db, "x")[1]
        policy_id = upload(client, token, policy_bytes).json()["id"]
        sha = client.get(f"/v1/policies/{policy_id}", headers=bearer(token)).json()["sha256"]
        policy_path(settings.data_dir, sha).unlink()  # e.g. a second API process with its own data dir
        response = _submit(client, token, {"scenario": "preset:paper-4-targets", "policy": policy_id})
        body = assert_problem(response, 503)
        listed = client.get("/v1/evaluations", headers=bearer(token)).json()["items"]
    assert "HARVEST_DATA_DIR" in body["detail"] and sha in body["detail"]
    assert str(settings.data_dir) not in body["detail"]  # the server's paths stay in its log
    assert response.headers["retry-after"]
    assert listed == []


@pytest.mark.parametrize(
    "damage",
    [lambda data: data[:-10], lambda data: data[:-4] + b"\x7f\x7f\x7f\x7f"],
    ids=["truncated", "bytes changed"],
)
def test_a_damaged_stored_policy_file_is_a_logged_500_not_the_callers_422(
    tmp_path: Path, policy_bytes: bytes, damage: Any, caplog: pytest.LogCaptureFixture
) -> None:
    settings = make_settings(tmp_path, blob_store="filesystem")
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        token = create_key(client.app.state.services.db, "x")[1]
        policy_id = upload(client, token, policy_bytes).json()["id"]
        sha = client.get(f"/v1/policies/{policy_id}", headers=bearer(token)).json()["sha256"]
        path = policy_path(settings.data_dir, sha)
        path.write_bytes(damage(path.read_bytes()))  # a disk fault, an operator's mistake
        with caplog.at_level(logging.ERROR, logger="harvest.service"):
            response = _submit(client, token, {"scenario": "preset:paper-4-targets", "policy": policy_id})
    body = assert_problem(response, 500)
    assert "errors" not in body and "damaged" in body["detail"] and sha in body["detail"]
    assert any(r.levelno == logging.ERROR and sha in r.getMessage() for r in caplog.records)


def test_a_core_error_outside_a_caller_input_check_is_a_logged_500(
    tmp_path: Path, policy_bytes: bytes, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Only a route's core_errors_at makes a core error the caller's (4xx naming the field);
    one raised anywhere else is the server's."""
    from harvest_core.errors import EvaluationError
    from service.routes import evaluations

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise EvaluationError("the cost model's coefficients do not load")

    monkeypatch.setattr(evaluations, "_estimate", broken)
    with TestClient(create_app(make_settings(tmp_path)), raise_server_exceptions=False) as client:
        token = create_key(client.app.state.services.db, "x")[1]
        policy_id = upload(client, token, policy_bytes).json()["id"]
        with caplog.at_level(logging.ERROR, logger="harvest.service"):
            response = _submit(client, token, {"scenario": "preset:paper-4-targets", "policy": policy_id})
    body = assert_problem(response, 500)
    assert "coefficients" not in body["detail"] and "errors" not in body
    assert any("coefficients" in r.getMessage() for r in caplog.records if r.levelno == logging.ERROR)


def test_lists_leave_the_reports_out(client: Any, token: str, policy_id: str, db: Database) -> None:
    body = {"scenario": "preset:paper-4-targets", "policy": policy_id}
    done, waiting = _submit(client, token, body).json(), _submit(client, token, body).json()
    store = JobStore(db)
    claim = store.claim("w", 30)
    assert claim.job.id == done["id"]
    store.finish(done["id"], claim.lease_token, JobStatus.SUCCEEDED, result=MINIMAL_REPORT)
    items = client.get("/v1/evaluations", headers=bearer(token)).json()["items"]
    assert [(j["id"], j["status"], j["has_result"]) for j in items] == [
        (waiting["id"], "queued", False),
        (done["id"], "succeeded", True),
    ]
    assert all("result" not in j for j in items)
    one = client.get(f"/v1/evaluations/{done['id']}", headers=bearer(token)).json()
    assert one["result"] == MINIMAL_REPORT and one["has_result"]
    assert {k: v for k, v in one.items() if k != "result"} == items[1]


def test_non_finite_numbers_are_refused(client: Any, token: str, policy_id: str) -> None:
    raw = '{"scenario": "preset:paper-4-targets", "policy": "POLICY", "epsilons": [1e999]}'.replace("POLICY", policy_id)
    response = client.post("/v1/evaluations", content=raw, headers=bearer(token) | {"Content-Type": "application/json"})
    assert_problem(response, 422)
    raw = '{"scenario": "preset:paper-4-targets", "policy": "POLICY", "gate": {"x": NaN}}'.replace("POLICY", policy_id)
    response = client.post("/v1/evaluations", content=raw, headers=bearer(token) | {"Content-Type": "application/json"})
    assert_problem(response, 422)


def test_idempotency_key(client: Any, token: str, other_token: str, policy_id: str, policy_bytes: bytes) -> None:
    body = {"scenario": "preset:paper-4-targets", "policy": policy_id, "episodes": 5}
    first = _submit(client, token, body, key="retry-1")
    again = _submit(client, token, dict(reversed(list(body.items()))), key="retry-1")  # same body, other key order
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    defaults_spelled_out = _submit(client, token, body | {"seed": 0, "attacks": []}, key="retry-1")
    assert defaults_spelled_out.json()["id"] == first.json()["id"]
    conflict = assert_problem(_submit(client, token, body | {"episodes": 6}, key="retry-1"), 422)
    assert "Idempotency-Key" in conflict["detail"]
    theirs = upload(client, other_token, policy_bytes).json()["id"]
    other = _submit(client, other_token, body | {"policy": theirs}, key="retry-1")
    assert other.status_code == 202 and other.json()["id"] != first.json()["id"]
    assert _submit(client, token, body, key="retry-2").json()["id"] != first.json()["id"]
    assert len(client.get("/v1/evaluations", headers=bearer(token)).json()["items"]) == 2
    assert_problem(_submit(client, token, body, key="k" * 300), 422)


def test_cancel(client: Any, token: str, other_token: str, policy_id: str, db: Database) -> None:
    body = {"scenario": "preset:paper-4-targets", "policy": policy_id}
    queued = _submit(client, token, body).json()
    assert_problem(client.post(f"/v1/evaluations/{queued['id']}/cancel", headers=bearer(other_token)), 404)
    cancelled = client.post(f"/v1/evaluations/{queued['id']}/cancel", headers=bearer(token))
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"
    assert "retry-after" not in cancelled.headers
    assert client.post(f"/v1/evaluations/{queued['id']}/cancel", headers=bearer(token)).status_code == 200
    running = _submit(client, token, body).json()
    store = JobStore(db)
    claim = store.claim("w", 30)
    assert claim.job.id == running["id"]
    pending = client.post(f"/v1/evaluations/{running['id']}/cancel", headers=bearer(token))
    assert pending.status_code == 202 and pending.json()["cancel_requested"] and pending.json()["status"] == "running"
    store.finish(running["id"], claim.lease_token, JobStatus.CANCELLED)
    done = _submit(client, token, body).json()
    claim = store.claim("w", 30)
    store.finish(done["id"], claim.lease_token, JobStatus.SUCCEEDED, result=MINIMAL_REPORT)
    finished = client.get(f"/v1/evaluations/{done['id']}", headers=bearer(token))
    assert finished.json()["result"] == MINIMAL_REPORT and "retry-after" not in finished.headers
    assert (
        "already succeeded"
        in assert_problem(client.post(f"/v1/evaluations/{done['id']}/cancel", headers=bearer(token)), 409)["detail"]
    )
    assert_problem(client.post("/v1/evaluations/ev_nope/cancel", headers=bearer(token)), 404)


def test_every_id_the_service_makes_is_well_formed() -> None:
    # One definition of the id format (harvest_store.ids): what sortable_id makes, well_formed takes.
    from harvest_store.ids import new_job_id, sortable_id
    from service.routes.common import well_formed

    made = [new_job_id(), sortable_id("sc_"), sortable_id("po_"), sortable_id("key_")]
    assert all(well_formed(i) for i in made), made
    assert not any(well_formed(i[:-1]) or well_formed(i + "0") for i in made)


def test_get_evaluation_serialises_the_job_once(
    client: Any, token: str, policy_id: str, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The most polled route skips FastAPI's response_model pass (validate the model again,
    dump it, json.dumps that: most of its cost, docs/benchmarks.md); the body is the JSON that
    pass would have produced, and the route's OpenAPI schema is unchanged."""
    import fastapi.routing

    from service.auth import authenticate
    from service.views import public_of

    body = {"scenario": "preset:paper-4-targets", "policy": policy_id}
    done, queued = _submit(client, token, body).json()["id"], _submit(client, token, body).json()["id"]
    store = JobStore(db)
    claim = store.claim("w", 30)  # the oldest queued job
    assert claim.job.id == done
    store.finish(done, claim.lease_token, JobStatus.SUCCEEDED, result=MINIMAL_REPORT)

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("serialised by FastAPI's response_model pass")

    monkeypatch.setattr(fastapi.routing, "serialize_response", refuse)
    owner = authenticate(db, token)
    for job_id in (queued, done):
        got = client.get(f"/v1/evaluations/{job_id}", headers=bearer(token))
        assert got.status_code == 200 and got.headers["content-type"] == "application/json"
        assert got.json() == public_of(store.get(owner, job_id)).model_dump(mode="json", by_alias=True)
        assert ("retry-after" in got.headers) == (job_id == queued)
    schema = client.get("/openapi.json").json()["paths"]["/v1/evaluations/{evaluation_id}"]["get"]["responses"]["200"]
    assert schema["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/EvaluationPublic"}


def test_get_evaluation_validates_the_report_from_its_stored_text(
    client: Any, token: str, policy_id: str, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The route reads the report as the JSON text stored (JobStore.get_with_result_json) and
    validates it from text: never decoded to Python and validated again, the cost that
    dominated a finished job's poll (docs/benchmarks.md, API). The body is that of the Job read."""
    from harvest_core.evaluation.report import Report
    from service.auth import authenticate
    from service.views import public_of

    body = {"scenario": "preset:paper-4-targets", "policy": policy_id}
    done = _submit(client, token, body).json()["id"]
    store = JobStore(db)
    claim = store.claim("w", 30)
    assert claim is not None and claim.job.id == done
    store.finish(done, claim.lease_token, JobStatus.SUCCEEDED, result=MINIMAL_REPORT)
    owner = authenticate(db, token)
    expected = public_of(store.get(owner, done)).model_dump(mode="json", by_alias=True)

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the report was decoded to Python and validated from that")

    monkeypatch.setattr(Report, "model_validate", refuse)
    got = client.get(f"/v1/evaluations/{done}", headers=bearer(token))
    assert got.status_code == 200 and got.json() == expected and got.json()["result"] is not None
    other = create_key(db, "other")[1]  # another owner still sees nothing of it
    assert client.get(f"/v1/evaluations/{done}", headers=bearer(other)).status_code == 404


def test_check_runs_every_check_and_queues_nothing(client: Any, token: str, policy_id: str) -> None:
    from tests.service.api_helpers import bearer

    body = {"scenario": "preset:paper-4-targets", "policy": policy_id, "attacks": ["uniform"], "epsilons": [0.05]}
    checked = client.post("/v1/evaluations/check", json=body, headers=bearer(token))
    assert checked.status_code == 200, checked.text
    assert checked.json()["estimated_seconds"] > 0 and checked.json()["request"]["attacks"] == ["uniform"]
    # Without a policy: the rest is checked (before an upload), and there is no estimate.
    bare = client.post("/v1/evaluations/check", json={**body, "policy": ""}, headers=bearer(token))
    assert bare.status_code == 200 and bare.json()["estimated_seconds"] is None
    bad = client.post("/v1/evaluations/check", json={**body, "policy": "", "epsilons": [2.0]}, headers=bearer(token))
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "body.epsilons[0]"
    assert client.get("/v1/evaluations", headers=bearer(token)).json()["items"] == []
