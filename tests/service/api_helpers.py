"""Helpers for the API tests (imported by name: tests/service is on sys.path when they run)."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Any

from harvest_core.scenario import PRESETS
from service.config import Settings

# pg_schema (PostgreSQL schemas) and fake_jobs (worker stand-ins) live with the worker tests.
WORKER_TESTS = Path(__file__).resolve().parents[1] / "workers"
if str(WORKER_TESTS) not in sys.path:
    sys.path.insert(0, str(WORKER_TESTS))

with warnings.catch_warnings():
    # Starlette suggests httpx2 for its test client; httpx works and is what the venv has.
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

__all__ = ["MINIMAL_REPORT", "TestClient", "assert_problem", "bearer", "make_settings", "scenario_json", "upload"]


def make_settings(tmp_path: Path, **changes: Any) -> Settings:
    defaults: dict[str, Any] = {"database_url": f"sqlite:///{tmp_path / 'api.db'}", "data_dir": tmp_path / "data"}
    return Settings(**(defaults | changes))


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def scenario_json(name: str = "paper-4-targets") -> dict[str, Any]:
    return PRESETS[name].model_dump(mode="json")


def upload(client: Any, token: str, data: bytes, filename: str = "p.safetensors") -> Any:
    return client.post("/v1/policies", files={"file": (filename, data, "application/octet-stream")}, headers=bearer(token))


def assert_problem(response: Any, status: int) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["status"] == status and body["title"] and body["detail"]
    return body


# A valid SPEC §7 report (one nominal condition, no gate), for tests that finish a job by hand:
# the API types `result` as the Report model.
_ECT = {"mean": 10.0, "std": 0.0, "min": 10.0, "max": 10.0, "p50": 10.0, "p95": 10.0, "ci95": [10.0, 10.0]}
MINIMAL_REPORT: dict[str, Any] = {
    "scenario_sha256": "0" * 64, "policy_sha256": "1" * 64, "seed": 0, "episodes": 1, "version": "test",
    "termination": "data", "ci_method": "test",
    "conditions": [{
        "attack": "none", "epsilon": 0.0, "episodes": 1, "ect": _ECT, "completion_rate": 1.0, "steps_mean": 10.0,
        "hover_time_mean": 1.0, "travel_time_mean": 9.0, "target_completion_time_mean": [5.0], "degradation": 0.0,
        "action_shift_mean": 0.0, "attack_settings": {}, "diagnostics": {},
        "sample_trajectory": {"positions": [[[0.0, 0.0]]], "collected": [[0.0]]},
    }],
    "gate": None,
}
