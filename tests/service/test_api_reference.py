"""`"reference": true` (SPEC v2 §7): accepted and stored with the job; the gate's
max_optimality_gap without it is a 422 naming the field; the worker's plan is cached per
scenario sha256 in the shared blob store, so a scenario is planned once."""

from __future__ import annotations

import json
from typing import Any

from harvest_core.planning.gap import BestKnown
from harvest_core.policies.bundle import read_bundle
from harvest_core.sim.scenario import PRESETS, scenario_sha256
from harvest_store.blobs import FileBlobs
from tests.service.api_helpers import assert_problem, bearer, upload
from workers import reference_cache
from workers.jobs import JobPayload
from workers.runner import run_evaluation


def test_reference_is_accepted_and_a_gap_gate_needs_it(client: Any, token: str, policy_bytes: bytes) -> None:
    policy = upload(client, token, policy_bytes).json()["id"]
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 1}
    response = client.post("/v1/evaluations", json={**body, "reference": True}, headers=bearer(token))
    assert response.status_code == 202 and response.json()["reference"] is True
    problem = assert_problem(
        client.post("/v1/evaluations", json={**body, "gate": {"max_optimality_gap": 0.1}}, headers=bearer(token)), 422
    )
    assert problem["errors"][0]["field"] == "body.gate.max_optimality_gap"
    assert_problem(client.post("/v1/evaluations", json={**body, "reference": "yes"}, headers=bearer(token)), 422)


def test_worker_plans_once_per_scenario(tmp_path, policy_bytes: bytes, monkeypatch) -> None:
    calls = []

    def fake_plan(scenario, *, seed=0, time_limit=60.0):
        calls.append(scenario.name)
        return BestKnown(12.5, "fake planner", 11.25)

    monkeypatch.setattr("harvest_core.planning.gap.plan_reference", fake_plan)
    scenario = PRESETS["paper-4-targets"]
    sha = read_bundle(policy_bytes).sha256
    blobs = FileBlobs(tmp_path)
    blobs.put(sha, policy_bytes)
    payload = JobPayload(
        scenario=scenario.model_dump(mode="json"),
        scenario_ref="preset:paper-4-targets",
        scenario_sha256=scenario_sha256(scenario),
        policy_id="po_x",
        policy_sha256=sha,
        episodes=1,
        seed=0,
        reference=True,
        gate={"max_optimality_gap": 10.0},
    )
    reports = [
        run_evaluation(payload, blobs=blobs, progress=lambda f: None, should_cancel=lambda: False) for _ in range(2)
    ]
    assert calls == ["paper-4-targets"]  # the second job read the cache
    assert reports[0]["reference"] == reports[1]["reference"]
    nominal = reports[0]["conditions"][0]["ect"]["mean"]
    assert reports[0]["reference"]["best_known_ect"] == min(12.5, nominal)
    stored = json.loads(blobs.get(reference_cache.reference_key(payload.scenario_sha256)))
    assert stored["ect"] == 12.5 and stored["proved_lower_bound"] == 11.25
    # The proved bound travels with the cached plan: both jobs report it and its gap.
    assert reports[1]["reference"]["proved_lower_bound"] == 11.25
    assert reports[1]["reference"]["proved_optimality_gap"] == nominal / 11.25 - 1
    assert [c["passed"] for c in reports[0]["gate"]["checks"] if c["metric"] == "optimality_gap"] == [True]
