"""Issue 28, D7 and D8: the storage failing under a running API. A database that goes away
(restarting) is a 503 problem+json with Retry-After on a connection that stays open; a full disk
is a 507 saying the storage is full, /readyz says so, and all is well once space is freed."""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import pytest

from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, bearer, make_settings, scenario_json, serve_on_socket

SCENARIO = scenario_json()


class DroppingProxy:
    """A TCP relay in front of PostgreSQL that the test can take down (every connection through
    it closed, new ones closed on arrival: what a client sees while the server restarts) and bring
    back up, without touching the server other tests share."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.up = True
        self._open: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if not self.up:
                client.close()
                continue
            try:
                server = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._open += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        for s in (source, sink):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def take_down(self) -> None:
        self.up = False
        with self._lock:
            for s in self._open:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()
            self._open.clear()

    def bring_up(self) -> None:
        self.up = True

    def close(self) -> None:
        self.take_down()
        self.listener.close()


def _call(conn: http.client.HTTPConnection, method: str, path: str, token: str, body: Any = None) -> tuple[int, Any]:
    headers = {**bearer(token), "Content-Type": "application/json"}
    conn.request(method, path, body=None if body is None else json.dumps(body), headers=headers)
    response = conn.getresponse()
    raw = response.read()
    assert response.getheader("connection", "").lower() != "close", (response.status, raw)
    return response.status, (response.getheader("content-type"), response.getheader("retry-after"), raw)


def _assert_unavailable(answer: tuple[int, Any]) -> None:
    status, (content_type, retry_after, raw) = answer
    assert status == 503 and content_type == "application/problem+json", (status, raw)
    assert retry_after is not None and int(retry_after) > 0
    assert "database is unavailable" in json.loads(raw)["detail"]


@pytest.fixture
def proxied_postgres(tmp_path: Path) -> Iterator[tuple[DroppingProxy, Settings]]:
    from tests.workers.pg_schema import postgres_schema_url

    for url in postgres_schema_url():
        parts = urlsplit(url)
        proxy = DroppingProxy((parts.hostname or "127.0.0.1", parts.port or 5432))
        netloc = f"{parts.username}@127.0.0.1:{proxy.port}" if parts.username else f"127.0.0.1:{proxy.port}"
        proxied = urlunsplit(parts._replace(netloc=netloc))
        try:
            yield proxy, make_settings(tmp_path, database_url=proxied, auth_cache_seconds=0)
        finally:
            proxy.close()


@pytest.mark.postgres
def test_a_database_that_goes_away_is_a_503_on_a_connection_kept(
    proxied_postgres: tuple[DroppingProxy, Settings],
) -> None:
    proxy, settings = proxied_postgres
    for port in serve_on_socket(settings):
        db = Database(settings.database_url)
        token = create_key(db, "alice")[1]
        db.dispose()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        assert _call(conn, "GET", "/v1/scenarios", token)[0] == 200
        sock = conn.sock
        proxy.take_down()
        for method, path, body in (("GET", "/v1/scenarios", None), ("POST", "/v1/scenarios", SCENARIO)):
            _assert_unavailable(_call(conn, method, path, token, body))
        assert conn.sock is sock  # the same connection throughout
        conn.request("GET", "/readyz")
        assert conn.getresponse().status == 503
        conn.close()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        conn.request("GET", "/readyz")
        assert conn.getresponse().status == 503  # fine, it said so before this issue too
        proxy.bring_up()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        assert _call(conn, "POST", "/v1/scenarios", token, SCENARIO)[0] == 201
        assert _call(conn, "GET", "/v1/scenarios", token)[0] == 200


def _restart_problem() -> str | None:
    if os.environ.get("HARVEST_TEST_RESTART_POSTGRES") != "1" and os.environ.get("CI") != "true":
        return "restarts the PostgreSQL server other tests share: set HARVEST_TEST_RESTART_POSTGRES=1 (CI=true runs it)"
    if shutil.which("pg_ctlcluster") is None or not Path("/etc/postgresql").is_dir():
        return "no pg_ctlcluster (a Debian-style PostgreSQL) to restart the server with"
    if os.geteuid() != 0:
        return "restarting PostgreSQL needs root"
    return None


def _restart_postgres(version: str, done: threading.Event) -> None:
    subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "restart"], check=True, timeout=60)
    done.set()


@pytest.mark.postgres
def test_a_real_postgresql_restart_is_503s_then_200s_on_one_connection(tmp_path: Path) -> None:
    """Requests on one connection while PostgreSQL really restarts: every answer a 200 or a 503
    problem+json with Retry-After, never a 500 or a dropped connection."""
    problem = _restart_problem()
    if problem is not None:
        pytest.skip(problem)
    from tests.workers.pg_schema import postgres_schema_url

    version = sorted(os.listdir("/etc/postgresql"))[-1]
    for url in postgres_schema_url():
        settings = make_settings(tmp_path, database_url=url, auth_cache_seconds=0)
        for port in serve_on_socket(settings):
            db = Database(url)
            token = create_key(db, "alice")[1]
            db.dispose()
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            assert _call(conn, "GET", "/v1/scenarios", token)[0] == 200
            sock, answers, done = conn.sock, [], threading.Event()

            thread = threading.Thread(target=_restart_postgres, args=(version, done))
            thread.start()
            while not done.is_set():
                answers.append(_call(conn, "GET", "/v1/scenarios", token))
            thread.join()
            deadline = time.monotonic() + 30
            while (answer := _call(conn, "GET", "/v1/scenarios", token))[0] != 200 and time.monotonic() < deadline:
                answers.append(answer)
                time.sleep(0.1)
            assert answer[0] == 200
            assert conn.sock is sock
            for status, _ in answers:
                assert status in (200, 503)
            for answer in answers:
                if answer[0] == 503:
                    _assert_unavailable(answer)


# -- a full disk -----------------------------------------------------------------------------


@pytest.fixture
def small_filesystem(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs of 8 MiB (root only), unmounted afterwards; skipped with the reason elsewhere."""
    mount = tmp_path / "small"
    mount.mkdir()
    try:
        result = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mount)], capture_output=True, text=True, timeout=30
        )
    except OSError as exc:
        result = None
        reason = str(exc)
    else:
        reason = result.stderr.strip()
    if result is None or result.returncode != 0:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true requires mounting a small tmpfs (root): {reason}")
        pytest.skip(f"cannot mount a small tmpfs to fill (needs root): {reason}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False, timeout=30)


def _fill(folder: Path) -> Path:
    filler = folder / "filler"
    with filler.open("wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    return filler


def test_a_full_disk_is_a_507_and_readiness_says_so(small_filesystem: Path, policy_bytes: bytes) -> None:
    settings = make_settings(
        small_filesystem, database_url=f"sqlite:///{small_filesystem / 'harvest.db'}", min_free_bytes=256 * 1024
    )
    with TestClient(create_app(settings)) as client:
        db = Database(settings.database_url)
        token = create_key(db, "alice")[1]
        db.dispose()
        assert client.get("/readyz").status_code == 200
        filler = _fill(small_filesystem)
        for response in (
            client.post("/v1/scenarios", json=SCENARIO, headers=bearer(token)),
            client.post("/v1/policies", files={"file": ("p.safetensors", policy_bytes)}, headers=bearer(token)),
        ):
            assert response.status_code == 507, response.text
            assert response.headers["content-type"] == "application/problem+json"
            assert "storage is full" in response.json()["detail"] and int(response.headers["retry-after"]) > 0
        ready = client.get("/readyz")
        assert ready.status_code == 503 and "storage full" in ready.json()["detail"]
        filler.unlink()
        assert client.get("/readyz").status_code == 200
        assert client.post("/v1/scenarios", json=SCENARIO, headers=bearer(token)).status_code == 201
