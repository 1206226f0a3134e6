"""Issue 12, defects 2, 6 and 7: clients that hang up, stall or frame a request badly.

The ASGI-level tests drive the app directly with a hand-written `receive`; the socket-level
ones run uvicorn (as `harvest serve` configures it) on a loopback port."""

from __future__ import annotations

import json
import logging
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import anyio
import pytest
from prometheus_client.parser import text_string_to_metric_families

from harvest_store.db import Database
from service.auth import create_key
from service.main import create_app
from tests.service.api_helpers import TestClient, bearer, make_settings, serve_on_socket

METRICS_TOKEN = "t" * 32


@pytest.fixture
def app_and_token(tmp_path: Path) -> Iterator[tuple[Any, str]]:
    with TestClient(create_app(make_settings(tmp_path, metrics_token=METRICS_TOKEN))) as client:
        yield client, create_key(client.app.state.services.db, "conn")[1]


def _call(
    app: Any, method: str, path: str, headers: dict[str, str], chunks: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Run one request through the ASGI app: `chunks` are what receive() returns, in order
    (then it waits for ever); returns what the app sent."""
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
        "state": {},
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


def test_a_client_hanging_up_during_an_upload_is_not_a_server_error(
    app_and_token: tuple[Any, str], caplog: pytest.LogCaptureFixture
) -> None:
    client, token = app_and_token
    boundary = "xyz"
    head = f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="p.safetensors"\r\n\r\n'.encode()
    headers = bearer(token) | {"Content-Type": f"multipart/form-data; boundary={boundary}", "Content-Length": "100000"}
    with caplog.at_level(logging.INFO):
        sent = _call(
            client.app,
            "POST",
            "/v1/policies",
            headers,
            [
                {"type": "http.request", "body": head + b"\x00" * 1000, "more_body": True},
                {"type": "http.disconnect"},
            ],
        )
    assert "unhandled error" not in caplog.text and "Traceback" not in caplog.text
    assert "client hung up" in caplog.text
    assert sent[0]["status"] == 499
    assert _statuses(client) == {"499": 1.0}  # not a 500


# -- on a socket: uvicorn as `harvest serve` configures it (service.server) ------------------


@pytest.fixture
def live(tmp_path: Path) -> Iterator[tuple[int, str]]:
    settings = make_settings(tmp_path, body_timeout_seconds=1.0, header_timeout_seconds=1.0)
    for port in serve_on_socket(settings):
        db = Database(settings.database_url)
        token = create_key(db, "sock")[1]
        db.dispose()
        yield port, token


def _exchange(port: int, *parts: bytes, pause: float = 0.0, keep_sending: bool = False) -> tuple[bytes, bool]:
    """Send `parts`, then read until the server closes; (what came back, whether it closed
    within 10 s). keep_sending: go on trickling bytes while waiting, as a slow client does."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        for part in parts:
            sock.sendall(part)
            time.sleep(pause)
        sock.settimeout(0.2)
        received, deadline = b"", time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                if keep_sending:
                    try:
                        sock.sendall(b"x" * 100)
                    except OSError:
                        return received, True
                continue
            except ConnectionResetError:
                return received, True
            if not chunk:
                return received, True
            received += chunk
        return received, False


def _status_and_type(raw: bytes) -> tuple[int, str]:
    head = raw.split(b"\r\n\r\n", 1)[0].decode("latin-1").split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in head[1:])
    return int(head[0].split()[1]), headers.get("content-type", "")


def test_headers_that_never_finish_are_a_408_and_the_connection_closes(live: tuple[int, str]) -> None:
    port, _ = live
    raw, closed = _exchange(port, b"POST /v1/scenarios HTTP/1.1\r\nHost: x\r\n", b"X-Slow: 1\r\n", pause=0.3)
    # Closed by the server, with its 408 (the client would have gone on trickling headers).
    assert closed
    assert _status_and_type(raw) == (408, "application/problem+json")


def test_a_body_shorter_than_its_content_length_is_a_408_and_the_connection_closes(live: tuple[int, str]) -> None:
    port, token = live
    head = (
        f"POST /v1/scenarios HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
        "Content-Type: application/json\r\nContent-Length: 100\r\n\r\n"
    )
    raw, closed = _exchange(port, head.encode() + b'{"name": ')
    assert closed
    assert _status_and_type(raw) == (408, "application/problem+json")


@pytest.mark.parametrize("authorised", [True, False])
def test_an_early_answer_closes_the_connection_while_the_client_goes_on_sending(
    live: tuple[int, str], authorised: bool
) -> None:
    port, token = live
    auth = f"Authorization: Bearer {token}\r\n" if authorised else ""
    head = (
        f"POST /v1/policies HTTP/1.1\r\nHost: x\r\n{auth}Content-Type: multipart/form-data; boundary=b\r\n"
        f"Content-Length: {10**9}\r\n\r\n"
    )
    raw, closed = _exchange(port, head.encode() + b"x" * 1000, keep_sending=True)
    assert closed
    assert _status_and_type(raw)[0] == 413  # the size is checked first, with or without a token
    assert b"connection: close" in raw.lower()


def test_an_early_401_closes_the_connection_too(live: tuple[int, str]) -> None:
    port, _ = live  # an upload is authenticated before its body is read
    head = (
        "POST /v1/policies HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        "Content-Length: 50000\r\n\r\n"
    )
    raw, closed = _exchange(port, head.encode() + b"{" * 10, keep_sending=True)
    assert closed
    assert _status_and_type(raw) == (401, "application/problem+json")


# (Content-Length twice with the same value is one Content-Length to h11, as RFC 9110 §8.6
# allows; the app refuses it should it ever reach it, see service.body_limit.)
@pytest.mark.parametrize(
    "framing",
    [
        "Content-Length: 5\r\nTransfer-Encoding: chunked\r\n",
        "Content-Length: 5\r\nContent-Length: 6\r\n",
        "Content-Length: abc\r\n",
        "Content-Length: -1\r\n",
    ],
)
def test_bad_or_ambiguous_framing_is_a_400_problem(live: tuple[int, str], framing: str) -> None:
    port, token = live
    head = (
        f"POST /v1/scenarios HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
        f"Content-Type: application/json\r\n{framing}\r\n"
    )
    raw, closed = _exchange(port, head.encode() + b"0\r\n\r\n")
    assert closed
    status, content_type = _status_and_type(raw)
    assert (status, content_type) == (400, "application/problem+json"), raw[:300]
    assert json.loads(raw.split(b"\r\n\r\n", 1)[1])["status"] == 400
