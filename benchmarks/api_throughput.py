"""Polling throughput: GET /v1/evaluations/{id} from N concurrent clients.

    .venv/bin/python benchmarks/api_throughput.py                    # own server, SQLite
    .venv/bin/python benchmarks/api_throughput.py --concurrency 32 --seconds 10
    .venv/bin/python benchmarks/api_throughput.py --database-url postgresql+psycopg://...

Starts uvicorn (one process, as `harvest serve` does) on a fresh database in a temporary
folder, creates a key and one queued job, then has N asyncio clients (httpx, keep-alive) poll
that job for the given time after a warm-up. Prints requests per second and latency
percentiles as JSON. Goal (issue 4): >= 1000 req/s with p99 <= 25 ms at 32 clients.

The clients share the machine with the server, so on a small machine they take CPU from it:
the figures are a floor, not the server's ceiling. `server_cpu_ms_per_request` (the server
process's CPU time over the requests it answered) does not depend on that: 1000 divided by it
is what one free core sustains.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process (Linux /proc), to report CPU per request: on a
    shared machine that is the figure that does not depend on what else is running."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prepare(database_url: str) -> tuple[str, str]:
    """A key and a queued job, written straight to the database (no worker runs it)."""
    sys.path.insert(0, str(ROOT))
    from service.auth import create_key
    from service.migrate import upgrade
    from workers.db import Database
    from workers.jobs import JobPayload
    from workers.store import JobStore

    upgrade(database_url)
    db = Database(database_url)
    key, token = create_key(db, "benchmark")  # the key's id is the owner of what it creates
    payload = JobPayload(
        scenario={}, scenario_ref="preset:paper-4-targets", scenario_sha256="0" * 64,
        policy_id="po_" + "0" * 24, policy_sha256="0" * 64, episodes=100, seed=0,
    )
    job, _ = JobStore(db).enqueue(owner=key.id, payload=payload)
    db.dispose()
    return token, job.id


async def _client(client: httpx.AsyncClient, path: str, until: float, warm_until: float, latencies: list[float], errors: list[int]) -> None:
    while (now := time.perf_counter()) < until:
        response = await client.get(path)
        done = time.perf_counter()
        if response.status_code != 200:
            errors.append(response.status_code)
        if now >= warm_until:
            latencies.append(done - now)


async def _run(base: str, token: str, job_id: str, concurrency: int, seconds: float, warmup: float, server_pid: int) -> dict[str, object]:
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base, headers={"Authorization": f"Bearer {token}"}, limits=limits, timeout=30) as client:
        start = time.perf_counter()
        warm_until = start + warmup
        until = warm_until + seconds
        latencies: list[float] = []
        errors: list[int] = []
        async def cpu_after_warmup() -> float | None:
            await asyncio.sleep(warmup)
            return _cpu_seconds(server_pid)

        clients = [_client(client, f"/v1/evaluations/{job_id}", until, warm_until, latencies, errors) for _ in range(concurrency)]
        cpu_start, *_ = await asyncio.gather(cpu_after_warmup(), *clients)
        cpu_end = _cpu_seconds(server_pid)
    latencies.sort()
    server_cpu = None if cpu_start is None or cpu_end is None else cpu_end - cpu_start

    def pct(q: float) -> float:
        return round(1000 * latencies[min(len(latencies) - 1, int(q * len(latencies)))], 2)

    return {
        "concurrency": concurrency,
        "seconds": seconds,
        "requests": len(latencies),
        "requests_per_second": round(len(latencies) / seconds, 1),
        "p50_ms": pct(0.50),
        "p90_ms": pct(0.90),
        "p99_ms": pct(0.99),
        "max_ms": round(1000 * latencies[-1], 2),
        "non_200": len(errors),
        "server_cpu_ms_per_request": None if server_cpu is None else round(1000 * server_cpu / max(1, len(latencies)), 3),
        "server_cpu_share": None if server_cpu is None else round(server_cpu / seconds, 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--concurrency", type=int, default=32)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=2.0)
    p.add_argument("--database-url", default=None, help="default: SQLite in a temporary folder")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="harvest-bench-") as tmp:
        url = args.database_url or f"sqlite:///{Path(tmp) / 'bench.db'}"
        token, job_id = _prepare(url)
        port = _free_port()
        env = {**os.environ, "HARVEST_DATABASE_URL": url, "HARVEST_DATA_DIR": str(Path(tmp) / "data")}
        server = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "service.main:create_app", "--port", str(port), "--log-level", "warning", "--no-access-log"],
            cwd=ROOT, env=env,
        )
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline or server.poll() is not None:
                    raise SystemExit("the server did not start")
                time.sleep(0.2)
            result = asyncio.run(_run(base, token, job_id, args.concurrency, args.seconds, args.warmup, server.pid))
        finally:
            server.terminate()
            server.wait(timeout=30)
    result.update(database=url.split(":", 1)[0], cpus=os.cpu_count(), python=platform.python_version(), machine=platform.machine())
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
