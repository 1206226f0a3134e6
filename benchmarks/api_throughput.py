"""Polling cost: GET /v1/evaluations/{id} from N concurrent clients, against a bare FastAPI
route returning the same JSON, on the same server stack, in one run.

    .venv/bin/python benchmarks/api_throughput.py                    # queued + succeeded job, h11
    .venv/bin/python benchmarks/api_throughput.py --http httptools --loop uvloop   # needs uvicorn[standard]
    .venv/bin/python benchmarks/api_throughput.py --job succeeded --rounds 3 --seconds 10
    .venv/bin/python benchmarks/api_throughput.py --api-workers 2      # harvest serve --api-workers 2
    .venv/bin/python benchmarks/api_throughput.py --bare-route async   # the bare route `async def`
    .venv/bin/python benchmarks/api_throughput.py --database-url postgresql+psycopg://...

Starts two uvicorn processes: harvest's API as `harvest serve` runs it (its h11 protocol and
settings, on a fresh database in a temporary folder, with a key and the jobs written straight
to the database), and a bare FastAPI app whose one route returns, as a plain dict, the very
JSON harvest returns for that job. Then, in alternating rounds, N asyncio clients (httpx,
keep-alive) poll each for the given time after a warm-up. The succeeded job carries a real
report (paper-4-targets' shipped policy, uniform + pgd at two epsilons, 20 episodes: 16 kB),
stored as a worker stores it (workers.worker.report_text). The bare route is a plain `def` (run
in FastAPI's threadpool), as most FastAPI apps write it; `--bare-route async` makes it `async
def`, the cheapest FastAPI route there is (harvest's GET is async).

The clients share the machine with the servers, so on a small machine requests per second are
a floor. `server_cpu_ms_per_request` (the server's CPU time over the requests it answered)
does not depend on that, and `ratio` (harvest over bare, from it) is the figure of issues 14
and 26 (goal: <= 1.3). The rounds alternate (harvest then bare, then bare then harvest, ...),
and `median_round_ratio` is the median of each round's harvest over the bare round beside it:
on a shared machine, the figure one disturbed round moves least (`round_ratios` lists them).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parent.parent
JOB_KINDS = ("queued", "succeeded")


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process and its children (uvicorn workers: Linux /proc), to
    report CPU per request: on a shared machine that is the figure that does not depend on
    what else is running."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return None
    own = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return own + sum(_cpu_seconds(int(c)) or 0.0 for c in children)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _report() -> dict[str, Any]:
    """A real report, as a worker would store it."""
    from harvest_core.evaluation.evaluate import evaluate
    from harvest_core.policies.bundle import load_bundle
    from harvest_core.sim.scenario import load_scenario

    scenario = load_scenario("preset:paper-4-targets")
    bundle = load_bundle(ROOT / "policies" / "paper-4-targets.safetensors")
    return evaluate(scenario, bundle, attacks=["uniform", "pgd"], epsilons=[0.025, 0.05], episodes=20, seed=0)


def prepare(database_url: str, kinds: list[str]) -> tuple[str, dict[str, str]]:
    """A key and one job of each kind, written straight to the database (no worker runs)."""
    sys.path.insert(0, str(ROOT))
    from harvest_store.db import Database
    from service.auth import create_key
    from service.migrate import upgrade
    from workers.jobs import JobPayload, JobStatus
    from workers.store import JobStore
    from workers.worker import report_text

    upgrade(database_url)
    db = Database(database_url)
    store = JobStore(db)
    key, token = create_key(db, "benchmark")  # the key's id is the owner of what it creates
    ids: dict[str, str] = {}
    for kind in sorted(kinds, key=lambda k: k != "succeeded"):  # the claim takes the oldest queued job
        payload = JobPayload(
            scenario={},
            scenario_ref="preset:paper-4-targets",
            scenario_sha256="0" * 64,
            policy_id="po_" + "0" * 24,
            policy_sha256="0" * 64,
            attacks=["uniform", "pgd"],
            epsilons=[0.025, 0.05],
            episodes=20,
            seed=0,
        )
        job, _ = store.enqueue(owner=key.id, payload=payload)
        if kind == "succeeded":
            claim = store.claim("benchmark", lease_seconds=3600)
            assert claim is not None and claim.job.id == job.id
            # As the worker stores it: as Report serialises it (workers.worker.report_text).
            store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result=report_text(_report()))
        ids[kind] = job.id
    db.dispose()
    return token, ids


# -- the servers -----------------------------------------------------------------------------


def _serve(
    kind: str, port: int, http: str, loop: str, body_file: str | None, api_workers: int = 1, bare_route: str = "sync"
) -> None:
    """Run one server in this process (the benchmark starts each with --serve)."""
    import uvicorn

    if kind == "harvest":
        from service.config import Settings
        from service.main import create_app
        from service.server import uvicorn_config

        # h11: harvest's own protocol on it, as `harvest serve` runs; httptools: uvicorn's.
        protocol = "harvest" if http == "h11" else http
        app = create_app(Settings()) if api_workers == 1 else None
        config = uvicorn_config(app, "127.0.0.1", port, Settings(), workers=api_workers, loop=loop, http=protocol)
        # As --log-level warning --no-access-log (the bare server's): the access log costs CPU.
        config.log_level, config.access_log = logging.WARNING, False
        config.configure_logging()
        from harvest_cli.service_commands import run_api

        run_api(config)  # what `harvest serve --api-workers N` runs
        return
    bodies = json.loads(Path(body_file or "").read_text())  # job id -> the JSON harvest returns
    app = bare_app(bodies, bare_route)
    uvicorn.run(app, host="127.0.0.1", port=port, http=http, loop=loop, log_level="warning", access_log=False)


def bare_app(bodies: dict[str, Any], bare_route: str = "sync") -> Any:
    """The bare FastAPI app: its one route returns, as a plain dict, the JSON harvest returns."""
    from fastapi import FastAPI

    app = FastAPI()

    def get_evaluation(evaluation_id: str) -> Any:  # a plain route: FastAPI encodes the dict
        return bodies[evaluation_id]

    async def get_evaluation_async(evaluation_id: str) -> Any:
        return bodies[evaluation_id]

    route = get_evaluation if bare_route == "sync" else get_evaluation_async
    app.get("/v1/evaluations/{evaluation_id}")(route)

    @app.get("/readyz")
    def ready() -> dict[str, str]:
        return {"status": "ready"}

    return app


def _start(
    kind: str, args: argparse.Namespace, env: dict[str, str], body_file: str | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    port = _free_port()
    command = [
        sys.executable,
        __file__,
        "--serve",
        kind,
        "--port",
        str(port),
        "--http",
        args.http,
        "--loop",
        args.loop,
        "--api-workers",
        str(args.api_workers),
        "--bare-route",
        args.bare_route,
    ]
    server = subprocess.Popen(command + (["--body-file", body_file] if body_file else []), cwd=ROOT, env=env)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return server, base
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline or server.poll() is not None:
            server.terminate()
            raise SystemExit(f"the {kind} server did not start")
        time.sleep(0.2)


# -- the clients -----------------------------------------------------------------------------


async def _client(
    client: httpx.AsyncClient, path: str, until: float, warm_until: float, latencies: list[float], errors: list[int]
) -> None:
    while (now := time.perf_counter()) < until:
        response = await client.get(path)
        done = time.perf_counter()
        if response.status_code != 200:
            errors.append(response.status_code)
        if now >= warm_until:
            latencies.append(done - now)


async def _run(
    base: str, token: str, path: str, concurrency: int, seconds: float, warmup: float, server_pid: int
) -> dict[str, Any]:
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(
        base_url=base, headers={"Authorization": f"Bearer {token}"}, limits=limits, timeout=30
    ) as client:
        start = time.perf_counter()
        warm_until = start + warmup
        until = warm_until + seconds
        latencies: list[float] = []
        errors: list[int] = []

        async def cpu_after_warmup() -> float | None:
            await asyncio.sleep(warmup)
            return _cpu_seconds(server_pid)

        clients = [_client(client, path, until, warm_until, latencies, errors) for _ in range(concurrency)]
        cpu_start, *_ = await asyncio.gather(cpu_after_warmup(), *clients)
        cpu_end = _cpu_seconds(server_pid)
    latencies.sort()
    server_cpu = None if cpu_start is None or cpu_end is None else cpu_end - cpu_start

    def pct(q: float) -> float:
        return round(1000 * latencies[min(len(latencies) - 1, int(q * len(latencies)))], 2)

    return {
        "requests": len(latencies),
        "requests_per_second": round(len(latencies) / seconds, 1),
        "p50_ms": pct(0.50),
        "p99_ms": pct(0.99),
        "non_200": len(errors),
        "server_cpu_s": None if server_cpu is None else round(server_cpu, 3),
        "server_cpu_ms_per_request": None
        if server_cpu is None
        else round(1000 * server_cpu / max(1, len(latencies)), 3),
    }


def summarise(rounds: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Harvest against bare from the rounds of one job: CPU per request over all rounds and
    their `ratio`, and the median of the rounds' own ratios (each round's harvest over the bare
    round beside it), which one round disturbed by the rest of the machine moves least."""
    cpu = {
        name: sum(r["server_cpu_s"] or 0 for r in rs) / max(1, sum(r["requests"] for r in rs))
        for name, rs in rounds.items()
    }
    per_round = [
        h["server_cpu_ms_per_request"] / b["server_cpu_ms_per_request"]
        for h, b in zip(rounds["harvest"], rounds["bare"], strict=True)
        if h["server_cpu_ms_per_request"] and b["server_cpu_ms_per_request"]
    ]
    return {
        "harvest_cpu_ms_per_request": round(1000 * cpu["harvest"], 3),
        "bare_cpu_ms_per_request": round(1000 * cpu["bare"], 3),
        "ratio": round(cpu["harvest"] / cpu["bare"], 2) if cpu["bare"] else None,
        "round_ratios": [round(r, 2) for r in per_round],
        "median_round_ratio": round(statistics.median(per_round), 2) if per_round else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--concurrency", type=int, default=32)
    p.add_argument("--seconds", type=float, default=5.0, help="measured seconds per server and round")
    p.add_argument("--warmup", type=float, default=1.0)
    p.add_argument(
        "--rounds", type=int, default=2, help="harvest, bare, bare, harvest...: drift on a shared machine hits both"
    )
    p.add_argument("--job", choices=[*JOB_KINDS, "both"], default="both")
    p.add_argument(
        "--http", choices=["h11", "httptools"], default="h11", help="both servers (httptools: uvicorn[standard])"
    )
    p.add_argument(
        "--loop", choices=["asyncio", "uvloop"], default="asyncio", help="both servers (uvloop: uvicorn[standard])"
    )
    p.add_argument(
        "--api-workers",
        type=int,
        default=1,
        help="harvest's API processes (harvest serve --api-workers); CPU is summed over them",
    )
    p.add_argument(
        "--bare-route", choices=["sync", "async"], default="sync", help="the bare route: def (threadpool) or async def"
    )
    p.add_argument("--database-url", default=None, help="default: SQLite in a temporary folder")
    p.add_argument("--serve", choices=["harvest", "bare"], help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--body-file", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.serve:
        sys.path.insert(0, str(ROOT))
        _serve(
            args.serve,
            args.port,
            args.http,
            args.loop,
            args.body_file,
            args.api_workers if args.serve == "harvest" else 1,
            args.bare_route,
        )
        return 0
    kinds = list(JOB_KINDS) if args.job == "both" else [args.job]
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="harvest-bench-") as tmp:
        url = args.database_url or f"sqlite:///{Path(tmp) / 'bench.db'}"
        token, ids = prepare(url, kinds)
        env = {
            **os.environ,
            "HARVEST_DATABASE_URL": url,
            "HARVEST_DATA_DIR": str(Path(tmp) / "data"),
            "HARVEST_MIGRATE_ON_START": "false",
        }
        harvest, harvest_base = _start("harvest", args, env)
        try:
            headers = {"Authorization": f"Bearer {token}"}
            bodies = {i: httpx.get(f"{harvest_base}/v1/evaluations/{i}", headers=headers).json() for i in ids.values()}
            body_file = Path(tmp) / "bodies.json"
            body_file.write_text(json.dumps(bodies))
            bare, bare_base = _start("bare", args, env, str(body_file))
            try:
                for kind, job_id in ids.items():
                    path = f"/v1/evaluations/{job_id}"
                    size = len(httpx.get(f"{harvest_base}{path}", headers=headers).content)
                    rounds: dict[str, list[dict[str, Any]]] = {"harvest": [], "bare": []}
                    servers = [("harvest", harvest, harvest_base), ("bare", bare, bare_base)]
                    for i in range(args.rounds):
                        # harvest, bare; then bare, harvest: a drift of the machine within a
                        # round pair falls on both servers alike.
                        for name, server, base in servers if i % 2 == 0 else servers[::-1]:
                            rounds[name].append(
                                asyncio.run(
                                    _run(base, token, path, args.concurrency, args.seconds, args.warmup, server.pid)
                                )
                            )
                    results[kind] = {"body_bytes": size, **summarise(rounds), "rounds": rounds}
            finally:
                bare.terminate()
                bare.wait(timeout=30)
        finally:
            harvest.terminate()
            harvest.wait(timeout=30)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    results.update(
        server_stack=f"uvicorn {args.http}/{args.loop}",
        api_workers=args.api_workers,
        bare_route=args.bare_route,
        concurrency=args.concurrency,
        seconds=args.seconds,
        rounds=args.rounds,
        database=url.split(":", 1)[0],
        cpus=os.cpu_count(),
        load_avg_1m=load,
        python=platform.python_version(),
        machine=platform.machine(),
    )
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
