"""Helpers for the API tests (`from tests.service.api_helpers import ...`: tests is a package)."""

from __future__ import annotations

import socket
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import uvicorn

from harvest_core.sim.scenario import PRESETS
from service.config import Settings
from service.main import create_app
from service.server import uvicorn_config
from tests.workers.fake_jobs import report_like

with warnings.catch_warnings():
    # Starlette suggests httpx2 for its test client; httpx works and is what the venv has.
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

__all__ = [
    "MINIMAL_REPORT",
    "TestClient",
    "assert_problem",
    "bearer",
    "long_evaluation",
    "make_settings",
    "scenario_json",
    "upload",
]


def make_settings(tmp_path: Path, **changes: Any) -> Settings:
    defaults: dict[str, Any] = {"database_url": f"sqlite:///{tmp_path / 'api.db'}", "data_dir": tmp_path / "data"}
    return Settings(**(defaults | changes))


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def scenario_json(name: str = "paper-4-targets") -> dict[str, Any]:
    return PRESETS[name].model_dump(mode="json")


def long_evaluation(policy: str) -> dict[str, Any]:
    """A real evaluation for the tests that stop or cancel one while it runs: it must still be
    running when they act, whatever the evaluator's speed, and stop within a step when asked.
    paper-4-targets' shared random policy never finishes, so 16 conditions (the server's
    epsilon limit) x 100 steps of 10,000 episodes (its episode limit): about 25 CPU seconds
    today, several even for a 10x faster evaluator, while one step (the stop's latency) is
    about 15 ms and a condition's bootstrap about 30 ms."""
    return {
        "scenario": "preset:paper-4-targets",
        "policy": policy,
        "attacks": ["uniform"],
        "epsilons": [round(0.005 * (i + 1), 3) for i in range(16)],
        "episodes": 10_000,
    }


def upload(client: Any, token: str, data: bytes, filename: str = "p.safetensors") -> Any:
    return client.post(
        "/v1/policies", files={"file": (filename, data, "application/octet-stream")}, headers=bearer(token)
    )


def assert_problem(response: Any, status: int) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["status"] == status and body["title"] and body["detail"]
    return body


# A valid SPEC §7 report, for tests that finish a job by hand (the API types `result`).
MINIMAL_REPORT: dict[str, Any] = report_like("test")


def serve_on_socket(settings: Settings) -> Iterator[int]:
    """`create_app(settings)` under uvicorn as `harvest serve` configures it (service.server),
    on a free loopback port in a thread: yields the port, stops the server after."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn_config(create_app(settings), "127.0.0.1", port, settings))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    yield port
    server.should_exit = True
    thread.join(timeout=30)
