"""harvest_client against the app in process (FastAPI's TestClient is an httpx.Client), and
against scripted answers (httpx.MockTransport) for retries, Retry-After and wait()."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import httpx
import pytest

from harvest_client import (
    Conflict,
    HarvestClient,
    InvalidRequest,
    NotFound,
    TransportError,
    Unauthorized,
    WaitTimeout,
)
from tests.service.api_helpers import TestClient, scenario_json

# ------------------------------------------------------------------ against the app


def test_typed_methods_against_the_app(client: TestClient, token: str, other_token: str, policy_bytes: bytes) -> None:
    api = HarvestClient(token=token, http=client)
    assert api.healthz().status == "ok"
    assert any(p.name == "paper-4-targets" for p in api.list_presets())
    scenario = api.create_scenario(scenario_json())
    assert api.get_scenario(scenario.id).sha256 == scenario.sha256
    policy, uploaded = api.ensure_policy(policy_bytes, "p.safetensors")
    again, uploaded_again = api.ensure_policy(policy_bytes)  # content-addressed: re-used
    assert uploaded and not uploaded_again and again.id == policy.id
    job = api.create_evaluation(scenario.id, policy.id, episodes=2, gate={"max_ect": 50.0}, idempotency_key="k-1")
    assert (
        api.create_evaluation(scenario.id, policy.id, episodes=2, gate={"max_ect": 50.0}, idempotency_key="k-1").id
        == job.id
    )
    assert job.status.value == "queued" and job.verdict == "none" and job.gate is not None and job.gate.max_ect == 50.0
    assert [e.id for e in api.iter_evaluations(policy=policy.id, page_size=1)] == [job.id]
    with pytest.raises(Conflict):
        api.get_junit(job.id)
    assert api.cancel_evaluation(job.id).status.value == "cancelled"
    assert api.wait(job.id).status.value == "cancelled"  # a terminal status ends the wait

    with pytest.raises(InvalidRequest) as bad:
        api.create_evaluation(scenario.id, policy.id, epsilons=[0.1, -1], episodes=0)
    assert set(bad.value.fields) == {"body.episodes", "body.epsilons[1]"} and bad.value.status == 422
    with pytest.raises(NotFound):
        HarvestClient(token=other_token, http=client).get_evaluation(job.id)  # another owner's
    with pytest.raises(Unauthorized):
        HarvestClient(token="hvst_nope", http=client).list_policies()


# ------------------------------------------------------------------ scripted answers

JOB_FIELDS: dict[str, Any] = {
    "id": "ev_000000000000000000000001",
    "progress": 0.0,
    "has_result": False,
    "verdict": "none",
    "error": None,
    "scenario": "preset:paper-4-targets",
    "scenario_sha256": "s",
    "policy": "po_000000000000000000000001",
    "policy_sha256": "p",
    "attacks": [],
    "epsilons": [],
    "episodes": 2,
    "seed": 0,
    "gate": None,
    "attempts": 0,
    "max_attempts": 3,
    "cancel_requested": False,
    "created_at": "2026-01-01T00:00:00Z",
    "started_at": None,
    "finished_at": None,
    "result": None,
}


def _job(status: str, **changes: Any) -> httpx.Response:
    return httpx.Response(200, json={**JOB_FIELDS, "status": status, **changes}, headers={"Retry-After": "3"})


def _scripted(
    answers: list[Callable[[httpx.Request], httpx.Response]],
) -> tuple[HarvestClient, list[httpx.Request], list[float]]:
    seen: list[httpx.Request] = []
    slept: list[float] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return answers.pop(0)(request)

    http = httpx.Client(base_url="http://harvest.test", transport=httpx.MockTransport(handler))
    return HarvestClient(token="hvst_x", http=http, sleep=slept.append), seen, slept


def _drop(request: httpx.Request) -> httpx.Response:
    raise httpx.ConnectError("connection reset", request=request)


def test_submission_retries_with_one_idempotency_key() -> None:
    busy = httpx.Response(
        503, json={"title": "Service Unavailable", "status": 503, "detail": "busy"}, headers={"Retry-After": "7"}
    )
    api, seen, slept = _scripted([_drop, lambda r: busy, lambda r: _job("queued")])
    job = api.create_evaluation("preset:paper-4-targets", "po_000000000000000000000001", episodes=2)
    assert job.status.value == "queued"
    keys = {r.headers["Idempotency-Key"] for r in seen}
    assert len(seen) == 3 and len(keys) == 1  # every attempt the same key: the server makes one job
    assert slept == [0.5, 7.0]  # backoff after the dropped connection, then the server's Retry-After
    assert json.loads(seen[0].content)["episodes"] == 2


def test_retries_end_and_uploads_are_not_repeated() -> None:
    api, seen, _ = _scripted([_drop] * 5)
    with pytest.raises(TransportError):
        api.get_evaluation("ev_000000000000000000000001")
    assert len(seen) == 5  # the first try and 4 retries
    api, seen, _ = _scripted([lambda r: httpx.Response(503, json={"title": "x", "status": 503, "detail": "d"})])
    with pytest.raises(Exception, match="503"):
        api.upload_policy(b"bytes")
    assert len(seen) == 1


@pytest.mark.parametrize("final", ["succeeded", "failed", "cancelled"])
def test_wait_honours_retry_after_and_ends_on_every_terminal_status(final: str) -> None:
    api, seen, slept = _scripted(
        [lambda r: _job("queued"), lambda r: _job("running", progress=0.5), lambda r: _job(final)]
    )
    progress: list[float] = []
    job = api.wait("ev_000000000000000000000001", on_progress=lambda j: progress.append(j.progress))
    assert job.status.value == final and slept == [3.0, 3.0] and progress == [0.0, 0.5, 0.0]


def test_wait_times_out_without_cancelling() -> None:
    api, seen, _ = _scripted([lambda r: _job("running")])
    with pytest.raises(WaitTimeout, match="still running"):
        api.wait("ev_000000000000000000000001", timeout=2.0)  # Retry-After 3 would overshoot
    assert all(r.method == "GET" for r in seen)


def test_a_non_problem_error_body_still_raises_typed() -> None:
    api, _, _ = _scripted([lambda r: httpx.Response(404, text="<html>nginx</html>")])
    with pytest.raises(NotFound, match="nginx"):
        api.get_policy("po_000000000000000000000001")


def test_the_client_sends_a_disruptions_own_epsilons(client: TestClient, token: str, policy_bytes: bytes) -> None:
    api = HarvestClient(token=token, http=client)
    policy, _ = api.ensure_policy(policy_bytes)
    job = api.create_evaluation(
        "preset:paper-4-targets", policy.id, attacks=["delay"], attack_epsilons={"delay": [1, 2]}, episodes=1
    )
    assert job.status.value == "queued"
    with pytest.raises(InvalidRequest) as bad:
        api.create_evaluation("preset:paper-4-targets", policy.id, attacks=["delay"], attack_epsilons={"delay": [1.5]})
    assert bad.value.fields == ["body.attack_epsilons.delay[0]"]
