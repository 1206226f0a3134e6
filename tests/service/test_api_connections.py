"""Issue 12, defects 2, 6 and 7: clients that hang up, stall or frame a request badly.

The ASGI-level tests drive the app directly with a hand-written `receive`; the socket-level
ones run uvicorn (as `harvest serve` configures it) on a loopback port."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import anyio
import pytest
from api_helpers import TestClient, bearer, make_settings
from prometheus_client.parser import text_string_to_metric_families

from service.auth import create_key
from service.main import create_app

METRICS_TOKEN = "t" * 32


@pytest.fixture
def app_and_token(tmp_path: Path) -> Iterator[tuple[Any, str]]:
    with TestClient(create_app(make_settings(tmp_path, metrics_token=METRICS_TOKEN))) as client:
        yield client, create_key(client.app.state.services.db, "conn")[1]


def _call(app: Any, method: str, path: str, headers: dict[str, str], chunks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Run one request through the ASGI app: `chunks` are what receive() returns, in order
    (then it waits for ever); returns what the app sent."""
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
        "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 50000), "server": ("127.0.0.1", 8000), "state": {},
    }
    pending, sent = list(chunks), []

    async def receive() -> dict[str, Any]:
        if pending:
            return pending.pop(0)
        await anyio.sleep_forever()
        raise AssertionError  # pragma: no cover

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    async def main() -> None:
        await app(scope, receive, send)

    anyio.run(main)
    return sent


def _statuses(client: TestClient) -> dict[str, float]:
    text = client.get("/metrics", headers=bearer(METRICS_TOKEN)).text
    return {
        s.labels["status"]: s.value
        for f in text_string_to_metric_families(text)
        for s in f.samples
        if s.name == "harvest_http_request_duration_seconds_count" and s.labels["route"] == "/v1/policies"
    }


def test_a_client_hanging_up_during_an_upload_is_not_a_server_error(app_and_token: tuple[Any, str], caplog: pytest.LogCaptureFixture) -> None:
    client, token = app_and_token
    boundary = "xyz"
    head = f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="p.safetensors"\r\n\r\n'.encode()
    headers = bearer(token) | {"Content-Type": f"multipart/form-data; boundary={boundary}", "Content-Length": "100000"}
    with caplog.at_level(logging.INFO):
        sent = _call(client.app, "POST", "/v1/policies", headers, [
            {"type": "http.request", "body": head + b"\x00" * 1000, "more_body": True},
            {"type": "http.disconnect"},
        ])
    assert "unhandled error" not in caplog.text and "Traceback" not in caplog.text
    assert "client hung up" in caplog.text
    assert sent[0]["status"] == 499
    assert _statuses(client) == {"499": 1.0}  # not a 500
