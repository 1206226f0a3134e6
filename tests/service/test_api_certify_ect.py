"""`"certify_ect": true` (SPEC §6c): accepted and stored with the job, run by the worker into
the report's certified block; the gate's max_certified_ect without it is a 422 naming the field."""

from __future__ import annotations

from typing import Any

from harvest_core.policies.bundle import read_bundle
from harvest_core.sim.scenario import Scenario, scenario_sha256
from harvest_store.blobs import FileBlobs
from tests.service.api_helpers import assert_problem, bearer, upload
from workers.jobs import JobPayload
from workers.runner import run_evaluation


def test_certify_ect_is_accepted_and_the_certified_gate_needs_it(client: Any, token: str, policy_bytes: bytes) -> None:
    policy = upload(client, token, policy_bytes).json()["id"]
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 1}
    response = client.post("/v1/evaluations", json={**body, "certify_ect": True}, headers=bearer(token))
    assert response.status_code == 202 and response.json()["certify_ect"] is True
    gate = {"gate": {"max_certified_ect": 20.0}}
    problem = assert_problem(client.post("/v1/evaluations", json={**body, **gate}, headers=bearer(token)), 422)
    assert problem["errors"][0]["field"] == "body.gate.max_certified_ect"
    assert_problem(client.post("/v1/evaluations", json={**body, "certify_ect": 1}, headers=bearer(token)), 422)


def test_the_worker_adds_the_certified_block(tmp_path, policy_bytes: bytes) -> None:
    bundle = read_bundle(policy_bytes)
    scenario = Scenario.model_validate(
        {
            "name": "api-certified",
            "targets": [{"position": [1.0, 1.0], "data": 0.5, "bandwidth": 1.0, "k": 0.7}] * bundle.manifest.n_targets,
            "agents": [{"start": [0.5, 0.5], "final": [1.0, 1.0]}] * bundle.manifest.n_agents,
            "height": 0.5,
            "rho_max": 1.0,
            "max_steps": 15,
            "arrive_tol": 0.05,
        }
    )
    blobs = FileBlobs(tmp_path)
    blobs.put(bundle.sha256, policy_bytes)
    payload = JobPayload(
        scenario=scenario.model_dump(mode="json"),
        scenario_ref="inline",
        scenario_sha256=scenario_sha256(scenario),
        policy_id="po_x",
        policy_sha256=bundle.sha256,
        attacks=["pgd"],
        epsilons=[0.001],
        episodes=1,
        seed=0,
        certify_ect=True,
    )
    report = run_evaluation(payload, blobs=blobs, progress=lambda f: None, should_cancel=lambda: False)
    assert "certified_ect_max" in report["conditions"][1]
    assert report["certified_ect"]["worst_case_bracket"][0]["epsilon"] == 0.001
