"""The nine cases of issue 28's campaign, as phases of benchmarks/reliability.py: each drives the
running `harvest serve` (or the CLI) the way the campaign did and returns its figures.

- silent-sockets: N sockets that never send a byte, then /healthz probes; how many answered
  200, and how long until the server had closed every silent socket;
- db-restart (PostgreSQL, with --restart-postgres): requests on one connection while
  `pg_ctlcluster ... restart` runs; answers by status, dropped connections;
- full-disk (root: a small tmpfs): an API on a SQLite database in a tmpfs that is then filled;
  answers to writes, /readyz, and whether writes succeed again once space is freed;
- metrics-cardinality: N requests with made-up methods and paths; /metrics series and size
  before and after;
- cookie-fuzz: N dashboard requests with malformed session cookies (raw latin-1 bytes); answers
  by status;
- session-after-signout: a copied cookie after its sign-out; two sign-ins in one second;
- zip-bomb: `harvest policy import --from sb3` on a zip whose member declares 1 kB and inflates
  to GiBs; exit code, stderr lines, peak memory of the process;
- bad-zips: the damaged zips of D6, each imported; exit codes and stderr lines;
- overflowing-policy: uploads of finite policies beyond float32's reach; answers by status.
"""

from __future__ import annotations

import http.client
import io
import json
import os
import random
import re
import select
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx

METHOD_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"


def _count(statuses: list[int | str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for s in statuses:
        counts[str(s)] = counts.get(str(s), 0) + 1
    return dict(sorted(counts.items()))


def silent_sockets(base: str, port: int, n: int, probes: int = 20) -> dict[str, Any]:
    socks = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(n)]
    opened = time.monotonic()
    answers: list[int | str] = []
    latencies = []
    for _ in range(probes):
        t0 = time.monotonic()
        try:
            answers.append(httpx.get(f"{base}/healthz", timeout=10).status_code)
        except httpx.TransportError as exc:
            answers.append(type(exc).__name__)
        latencies.append(time.monotonic() - t0)
        time.sleep(0.2)
    open_socks = {s.fileno(): s for s in socks}
    deadline = time.monotonic() + 90
    while open_socks and time.monotonic() < deadline:
        readable, _, _ = select.select(list(open_socks.values())[:500], [], [], 1.0)
        for sock in readable:
            try:
                data = sock.recv(65536)
            except OSError:
                data = b""
            if not data:
                del open_socks[sock.fileno()]
    for s in socks:
        s.close()
    return {
        "silent_sockets": n,
        "healthz_answers": _count(answers),
        "healthz_latency_max_s": round(max(latencies), 3),
        "closed_by_server": n - len(open_socks),
        "seconds_until_all_closed": round(time.monotonic() - opened, 1),
    }


def _request_on(conn: http.client.HTTPConnection, path: str, token: str) -> tuple[int, str | None, bool]:
    conn.request("GET", path, headers={"Authorization": f"Bearer {token}"})
    response = conn.getresponse()
    response.read()
    closes = (response.getheader("connection") or "").lower() == "close"
    return response.status, response.getheader("retry-after"), closes


def db_restart(base: str, port: int, token: str, seconds: float = 3.0) -> dict[str, Any]:
    """Requests on one kept-alive connection while PostgreSQL restarts, and for `seconds` after."""
    version = sorted(os.listdir("/etc/postgresql"))[-1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    _request_on(conn, "/v1/scenarios", token)
    done = threading.Event()
    took: list[float] = []

    def restart() -> None:
        t0 = time.monotonic()
        subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "restart"], check=True)
        took.append(time.monotonic() - t0)
        done.set()

    statuses: list[int | str] = []
    retry_after_missing = dropped = 0
    thread = threading.Thread(target=restart)
    thread.start()
    end = None
    while end is None or time.monotonic() < end:
        if done.is_set() and end is None:
            end = time.monotonic() + seconds
        try:
            status, retry_after, closes = _request_on(conn, "/v1/scenarios", token)
        except (OSError, http.client.HTTPException) as exc:
            statuses.append(type(exc).__name__)
            dropped += 1
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            continue
        statuses.append(status)
        retry_after_missing += status == 503 and retry_after is None
        if closes:
            dropped += 1
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    thread.join()
    return {
        "restart_seconds": round(took[0], 2),
        "answers": _count(statuses),
        "503_without_retry_after": retry_after_missing,
        "connections_dropped": dropped,
    }


def full_disk(repo: Path, policy_bytes: bytes, writes: int = 10) -> dict[str, Any]:
    """An API (uvicorn in this process, as `harvest serve` configures it) on SQLite in a 16 MiB
    tmpfs, filled; needs root to mount."""
    import uvicorn

    from harvest_store.db import Database
    from service.auth import create_key
    from service.config import Settings
    from service.main import create_app
    from service.server import uvicorn_config

    mount = Path(tempfile.mkdtemp(prefix="harvest-full-"))
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount)], capture_output=True)
    if mounted.returncode != 0:
        return {"skipped": f"cannot mount a tmpfs: {mounted.stderr.decode().strip()}"}
    try:
        settings = Settings(
            database_url=f"sqlite:///{mount / 'harvest.db'}", data_dir=mount / "data", min_free_bytes=256 * 1024
        )
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        server = uvicorn.Server(uvicorn_config(create_app(settings), "127.0.0.1", port, settings))
        threading.Thread(target=server.run, daemon=True).start()
        while not server.started:
            time.sleep(0.05)
        db = Database(settings.database_url)
        token = create_key(db, "full")[1]
        db.dispose()
        headers = {"Authorization": f"Bearer {token}"}
        from harvest_core.sim.scenario import PRESETS

        scenario = PRESETS["paper-4-targets"].model_dump(mode="json")
        filler = mount / "filler"
        with filler.open("wb") as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        answers: list[int | str] = []
        kinds = set()
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers, timeout=30) as client:
            for i in range(writes):
                try:
                    if i % 2:
                        r = client.post("/v1/policies", files={"file": ("p.safetensors", policy_bytes)})
                    else:
                        r = client.post("/v1/scenarios", json=scenario)
                    answers.append(r.status_code)
                    kinds.add(r.headers.get("content-type"))
                except httpx.TransportError as exc:
                    answers.append(type(exc).__name__)
            ready_full = client.get("/readyz").status_code
            filler.unlink()
            ready_after = client.get("/readyz").status_code
            after = client.post("/v1/scenarios", json=scenario).status_code
        server.should_exit = True
        time.sleep(0.5)
        return {
            "writes_on_full_disk": _count(answers),
            "content_types": sorted(k for k in kinds if k),
            "readyz_while_full": ready_full,
            "readyz_after_freeing": ready_after,
            "write_after_freeing": after,
        }
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
        shutil.rmtree(mount, ignore_errors=True)


def _metrics(base: str, token: str) -> tuple[int, int]:
    text = httpx.get(f"{base}/metrics", headers={"Authorization": f"Bearer {token}"}, timeout=60).text
    series = sum(1 for line in text.splitlines() if line.startswith("harvest_http_request_duration_seconds_count"))
    return series, len(text.encode())


def metrics_cardinality(base: str, metrics_token: str, n: int) -> dict[str, Any]:
    rng = random.Random(28)
    before = _metrics(base, metrics_token)
    with httpx.Client(base_url=base, timeout=30) as client:
        for i in range(n):
            method = "".join(rng.choice(METHOD_CHARS) for _ in range(8))
            path = "/v1/policies" if i % 2 else f"/no/such/{rng.getrandbits(64):x}"
            client.request(method, path)
    after = _metrics(base, metrics_token)
    return {
        "requests": n,
        "request_series_before": before[0],
        "request_series_after": after[0],
        "metrics_bytes_before": before[1],
        "metrics_bytes_after": after[1],
    }


def _raw_get(port: int, method: str, path: str, cookie: bytes) -> int | str:
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(
            f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 0\r\nConnection: close\r\n".encode()
            + b"Cookie: harvest_session="
            + cookie
            + b"\r\n\r\n"
        )
        head = b""
        while b"\r\n" not in head:
            chunk = sock.recv(4096)
            if not chunk:
                return "closed"
            head += chunk
    return int(head.split()[1])


def cookie_fuzz(port: int, n: int) -> dict[str, Any]:
    rng = random.Random(28)
    digits = [b"\xb2", b"\xb3", b"\xb9", b"1", b"0"]
    statuses: list[int | str] = []
    for i in range(n):
        kind = i % 4
        if kind == 0:  # key.expiry.mac with superscript digits in the expiry (D1)
            cookie = b"po_x." + b"".join(rng.choice(digits) for _ in range(10)) + b".m"
        elif kind == 1:  # random latin-1 bytes (no ; or control characters)
            cookie = bytes(rng.choice(range(0x21, 0xFF)) for _ in range(rng.randint(1, 80))).replace(b";", b"")
        elif kind == 2:  # a token-shaped cookie that is no session
            cookie = bytes(rng.choice(b"ABCabc019_-") for _ in range(43))
        else:  # too long
            cookie = b"a" * rng.randint(200, 4000)
        method, path = ("POST", "/ui/signout") if i % 5 == 0 else ("GET", "/ui/evaluations")
        statuses.append(_raw_get(port, method, path, cookie))
    return {"requests": n, "answers": _count(statuses)}


def session_after_signout(base: str, token: str) -> dict[str, Any]:
    def sign_in() -> httpx.Cookies:
        r = httpx.post(f"{base}/ui/signin", data={"api_key": token}, follow_redirects=False, timeout=30)
        return r.cookies

    first, second = sign_in(), sign_in()
    with httpx.Client(base_url=base, cookies=first, timeout=30) as browser:
        page = browser.get("/ui/new").text
        csrf = re.search(r'name="csrf" value="([^"]+)"', page)
        assert csrf is not None
        signed_out = browser.post("/ui/signout", data={"csrf": csrf.group(1)}, follow_redirects=False).status_code
    copied = httpx.get(f"{base}/ui/evaluations", cookies=first, follow_redirects=False, timeout=30)
    other = httpx.get(f"{base}/ui/evaluations", cookies=second, follow_redirects=False, timeout=30)
    return {
        "two_sign_ins_same_second_distinct": dict(first) != dict(second),
        "sign_out": signed_out,
        "copied_cookie_after_sign_out": copied.status_code,
        "copied_cookie_redirects_to": copied.headers.get("location"),
        "other_session_still": other.status_code,
    }


def _zip_with_declared_size(path: Path, inflated: int, declared: int) -> None:
    data_json = json.dumps({"policy_kwargs": {}}).encode()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("data", data_json)
        with archive.open("policy.pth", "w", force_zip64=inflated >= 2**31) as member:
            chunk = b"\0" * 2**20
            for _ in range(inflated // len(chunk)):
                member.write(chunk)
    raw = bytearray(path.read_bytes())
    name = b"policy.pth"
    for signature, name_at, size_at in ((b"PK\x03\x04", 30, 22), (b"PK\x01\x02", 46, 24)):
        start = 0
        while (start := raw.find(signature, start)) >= 0:
            if raw[start + name_at : start + name_at + len(name)] == name:
                raw[start + size_at : start + size_at + 4] = struct.pack("<I", declared)
                break
            start += 1
    path.write_bytes(bytes(raw))


def _import(repo: Path, path: Path, out: Path) -> dict[str, Any]:
    code = (
        "import resource, sys; from harvest_cli.main import main; rc = main(sys.argv[1:]); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)"
    )
    run = subprocess.run(
        [sys.executable, "-c", code, "policy", "import", "--from", "sb3", str(path), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=repo,
        env={**os.environ, "PYTHONPATH": str(repo)},
        timeout=900,
    )
    lines = run.stderr.splitlines()
    return {
        "exit_code": run.returncode,
        "stderr_lines": len(lines) - 1,
        "message": (lines[0] if len(lines) > 1 else "")[:200],
        "peak_rss_mb": round(int(lines[-1]) / 1024, 1) if lines and lines[-1].isdigit() else None,
    }


def zip_bomb(repo: Path, inflated: int = 2**31) -> dict[str, Any]:
    """The bomb, and for comparison a zip of the same members inflating to 1 MiB (the peak
    memory of a process that imports torch is mostly torch's)."""
    with tempfile.TemporaryDirectory(prefix="harvest-bomb-") as tmp:
        path, small = Path(tmp) / "bomb.zip", Path(tmp) / "small.zip"
        _zip_with_declared_size(path, inflated, declared=1000)
        _zip_with_declared_size(small, 2**20, declared=1000)
        figures = _import(repo, path, Path(tmp) / "p.safetensors")
        baseline = _import(repo, small, Path(tmp) / "p.safetensors")
        return {
            "zip_bytes": path.stat().st_size,
            "inflates_to": inflated,
            **figures,
            "peak_rss_mb_of_a_1_mib_member": baseline["peak_rss_mb"],
        }


def bad_zips(repo: Path) -> dict[str, Any]:
    sys.path.insert(0, str(repo))
    from tests.cli.test_policy_import_zips import CASES

    results = {}
    with tempfile.TemporaryDirectory(prefix="harvest-zips-") as tmp:
        for name, (build, _) in CASES.items():
            path = Path(tmp) / f"{name}.zip"
            path.write_bytes(build())
            figures = _import(repo, path, Path(tmp) / "p.safetensors")
            results[name] = {k: figures[k] for k in ("exit_code", "stderr_lines", "message")}
    return results


def overflowing_policy(base: str, token: str) -> dict[str, Any]:
    import torch

    from harvest_core.policies.bundle import encode_bundle
    from harvest_core.policies.network import init_bundle
    from harvest_core.sim.scenario import PRESETS

    bundle = init_bundle(PRESETS["paper-4-targets"], seed=0)
    m = bundle.manifest
    cases = {
        "log_std=-1e300": {"log_std": torch.full((m.action_dim,), -1e300, dtype=torch.float64)},
        "weight=1.7e308": {"actor.0.weight": torch.full_like(bundle.tensors["actor.0.weight"], 1.7e308)},
        "weight=-1.7e308": {"actor.0.bias": torch.full_like(bundle.tensors["actor.0.bias"], -1.7e308)},
        "obs_scale=5e-324": {"obs_scale": torch.full((m.obs_dim,), 5e-324, dtype=torch.float64)},
    }
    answers = {}
    for name, change in cases.items():
        data = encode_bundle(m, {**bundle.tensors, **change}, dtype=torch.float64)
        r = httpx.post(
            f"{base}/v1/policies",
            files={"file": ("p.safetensors", io.BytesIO(data))},
            headers={"Authorization": f"Bearer {token}"},
            timeout=60,
        )
        answers[name] = {"status": r.status_code, "detail": r.json().get("detail", "")[:120]}
    return answers
