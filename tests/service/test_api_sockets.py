"""Issue 28, D9: sockets that never send a byte. The header clock starts at the accept, and the
connection cap makes room by closing the longest-waiting idle connection, so silent sockets can
neither stay open for ever nor shut real clients out. uvicorn as `harvest serve` configures it
(service.server), on a loopback port."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import httpx
import pytest

from tests.service.api_helpers import make_settings, serve_on_socket


def _serve(tmp_path: Path, **settings_fields: float) -> Iterator[int]:
    yield from serve_on_socket(make_settings(tmp_path, **settings_fields))


@pytest.fixture
def quick_timeout(tmp_path: Path) -> Iterator[int]:
    yield from _serve(tmp_path, header_timeout_seconds=0.5)


@pytest.fixture
def small_cap(tmp_path: Path) -> Iterator[int]:
    # A header timeout far longer than the test: only the cap can free a slot.
    yield from _serve(tmp_path, header_timeout_seconds=600, max_connections=20)


def _closed_within(sock: socket.socket, seconds: float) -> tuple[bool, bytes]:
    sock.settimeout(seconds)
    received = b""
    try:
        while chunk := sock.recv(65536):
            received += chunk
    except TimeoutError:
        return False, received
    except ConnectionResetError:
        pass
    return True, received


def test_a_socket_that_never_sends_a_byte_is_closed_after_the_header_timeout(quick_timeout: int) -> None:
    with socket.create_connection(("127.0.0.1", quick_timeout), timeout=10) as sock:
        closed, received = _closed_within(sock, 20)
    assert closed
    assert received.startswith(b"HTTP/1.1 408 ")


def test_silent_sockets_beyond_the_cap_do_not_starve_real_clients(small_cap: int) -> None:
    with ExitStack() as stack:
        silent = [
            stack.enter_context(socket.create_connection(("127.0.0.1", small_cap), timeout=10)) for _ in range(60)
        ]
        for _ in range(5):
            response = httpx.get(f"http://127.0.0.1:{small_cap}/healthz", timeout=10)
            assert response.status_code == 200, response.text
        # The oldest silent sockets made room: closed, without a word.
        closed, received = _closed_within(silent[0], 10)
        assert closed and received == b""
