"""The app's own cost of GET /v1/evaluations/{id}, without a server: harvest's ASGI app and the
bare FastAPI app of api_throughput.py called directly, in one process, CPU time per request
(time.process_time), in alternating rounds.

    .venv/bin/python benchmarks/api_in_process.py                      # queued + succeeded job
    .venv/bin/python benchmarks/api_in_process.py --requests 6000 --bare-route async

No sockets, no HTTP parser, no clients competing for the cores: what is left is what the two apps
do differently (dependencies, middleware, the read, serialising), and on a shared machine the
figure moves much less than a server's. api_throughput.py measures the same route through
uvicorn, which adds the same server cost to both apps (so its ratio is nearer 1 than this one's).
Prints, per job, the least CPU per request over the rounds of each app, and the median of the
per-round ratios.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.api_throughput import bare_app, prepare  # noqa: E402


def _scope(path: str, token: str) -> dict[str, Any]:
    headers = [(b"host", b"127.0.0.1"), (b"authorization", f"Bearer {token}".encode()), (b"accept", b"*/*")]
    return {
        "type": "http",
        "asgi": {"version": "3.0", "spec_version": "2.3"},
        "http_version": "1.1",
        "method": "GET",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": headers,
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
        "state": {},
    }


async def _get(app: Any, path: str, token: str) -> list[dict[str, Any]]:
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    await app(_scope(path, token), receive, send)
    return sent


async def _started(app: Any) -> asyncio.Task[None]:
    """The app's lifespan, started (the task is kept by the caller: a collected one runs the
    app's cleanup)."""
    messages: asyncio.Queue[dict[str, str]] = asyncio.Queue()
    await messages.put({"type": "lifespan.startup"})
    ready = asyncio.Event()

    async def send(message: dict[str, Any]) -> None:
        if message["type"] == "lifespan.startup.complete":
            ready.set()
        elif message["type"] == "lifespan.startup.failed":
            raise SystemExit(f"the app did not start: {message}")

    task = asyncio.create_task(app({"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}}, messages.get, send))
    await ready.wait()
    return task


async def _measure(args: argparse.Namespace, token: str, ids: dict[str, str]) -> dict[str, Any]:
    from service.config import Settings
    from service.main import create_app

    harvest = create_app(Settings())
    lifespan = await _started(harvest)
    bodies = {}
    for job_id in ids.values():
        start, body = await _get(harvest, f"/v1/evaluations/{job_id}", token)
        assert start["status"] == 200, start
        bodies[job_id] = json.loads(body["body"])
    bare = bare_app(bodies, args.bare_route)
    apps = {"harvest": harvest, "bare": bare}
    per_round = max(1, args.requests // args.rounds)
    results: dict[str, Any] = {}
    for kind, job_id in ids.items():
        path = f"/v1/evaluations/{job_id}"
        for app in apps.values():  # warm-up: caches, the first connection, the threadpool
            for _ in range(100):
                await _get(app, path, token)
        times: dict[str, list[float]] = {name: [] for name in apps}
        for _ in range(args.rounds):
            for name, app in apps.items():
                t0 = time.process_time()
                for _ in range(per_round):
                    await _get(app, path, token)
                times[name].append(1000 * (time.process_time() - t0) / per_round)
        ratios = [h / b for h, b in zip(times["harvest"], times["bare"], strict=True)]
        results[kind] = {
            "harvest_cpu_ms_per_request": round(min(times["harvest"]), 3),
            "bare_cpu_ms_per_request": round(min(times["bare"]), 3),
            "ratio_of_least": round(min(times["harvest"]) / min(times["bare"]), 2),
            "median_ratio": round(statistics.median(ratios), 2),
        }
    lifespan.cancel()
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--requests", type=int, default=3000, help="per app and job, over all rounds")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--bare-route", choices=["sync", "async"], default="sync")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="harvest-bench-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        token, ids = prepare(url, ["queued", "succeeded"])
        os.environ.update(
            HARVEST_DATABASE_URL=url, HARVEST_DATA_DIR=str(Path(tmp) / "data"), HARVEST_MIGRATE_ON_START="false"
        )
        results = asyncio.run(_measure(args, token, ids))
    results.update(requests=args.requests, rounds=args.rounds, bare_route=args.bare_route)
    results["load_avg_1m"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
