"""The hostile campaign of issue 12, rerun against `harvest serve` on loopback only, bounded in
count and time, printing one JSON object of figures (docs/reliability.md has a run's output).

    .venv/bin/python benchmarks/reliability.py                     # SQLite in a temp dir
    .venv/bin/python benchmarks/reliability.py --database postgresql+psycopg://postgres@127.0.0.1:5432/test
    .venv/bin/python benchmarks/reliability.py --phases fuzz,submit   # a subset

Phases (each bounded; the whole run stops itself):
- fuzz: schemathesis against the live server's OpenAPI document, --checks all, a fixed seed;
- submit: N concurrent submissions; every one accepted, every job run to success exactly once;
- kill-worker: a worker SIGKILLed mid-job; seconds until its job is claimed again (the
  supervisor releases it; the lease would take HARVEST_LEASE_SECONDS);
- kill-api: `harvest serve` SIGKILLed and restarted under a stream of submissions retried with
  Idempotency-Key; none lost, none doubled;
- slow-clients: connections that send half their headers or less body than declared; how long
  until the server has closed every one, and a normal request's latency meanwhile;
- the nine cases of issue 28 (benchmarks/hostile_cases.py): silent-sockets, db-restart
  (PostgreSQL, only with --restart-postgres: it restarts the server), full-disk (root: a tmpfs),
  metrics-cardinality, cookie-fuzz, session-after-signout, zip-bomb, bad-zips,
  overflowing-policy.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import select
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
from serve_stack import METRICS_TOKEN, REPO, Serve, wait_for
from sqlalchemy import text

PHASES = (
    "fuzz",
    "submit",
    "kill-worker",
    "kill-api",
    "slow-clients",
    "silent-sockets",
    "db-restart",
    "full-disk",
    "metrics-cardinality",
    "cookie-fuzz",
    "session-after-signout",
    "zip-bomb",
    "bad-zips",
    "overflowing-policy",
)


def phase_fuzz(serve: Serve, token: str, examples: int, log: Path | None) -> dict[str, Any]:
    from fuzz_campaign import run_campaign  # benchmarks/ is on sys.path (main)

    return run_campaign(serve, token, examples, seed=12, log=log)


def _upload(serve: Serve, token: str) -> str:
    from harvest_core.policies.bundle import bundle_bytes
    from harvest_core.policies.network import init_bundle
    from harvest_core.sim.scenario import PRESETS

    data = bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=0))
    r = httpx.post(
        f"{serve.base}/v1/policies",
        files={"file": ("p.safetensors", data)},
        headers={"Authorization": f"Bearer {token}"},
        timeout=60,
    )
    r.raise_for_status()
    return r.json()["id"]


def phase_submit(serve: Serve, token: str, policy: str, n: int) -> dict[str, Any]:
    async def submit_all() -> list[httpx.Response]:
        limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
        async with httpx.AsyncClient(
            base_url=serve.base, headers={"Authorization": f"Bearer {token}"}, limits=limits, timeout=120
        ) as client:
            body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 1}
            return await asyncio.gather(
                *(client.post("/v1/evaluations", json=body | {"seed": 1000 + i}) for i in range(n))
            )

    started = time.monotonic()
    responses = asyncio.run(submit_all())
    accepted_s = time.monotonic() - started
    ids = {r.json()["id"] for r in responses if r.status_code == 202}
    wait_for(
        lambda: sum(1 for j in serve.job_rows() if j["id"] in ids and j["status"] == "succeeded") == len(ids),
        1200,
        "the jobs to finish",
    )
    rows = [j for j in serve.job_rows() if j["id"] in ids]
    return {
        "submitted": n,
        "accepted_202": sum(r.status_code == 202 for r in responses),
        "distinct_jobs": len(ids),
        "seconds_to_accept_all": round(accepted_s, 2),
        "seconds_to_finish_all": round(time.monotonic() - started, 1),
        "succeeded": sum(j["status"] == "succeeded" for j in rows),
        "attempts_over_1": sum(j["attempts"] > 1 for j in rows),
    }


def phase_kill_worker(serve: Serve, token: str, policy: str) -> dict[str, Any]:
    headers = {"Authorization": f"Bearer {token}"}
    body = {
        "scenario": "preset:paper-4-targets",
        "policy": policy,
        "attacks": ["uniform"],
        "epsilons": [0.01, 0.02, 0.03, 0.04, 0.05],
        "episodes": 3000,
    }
    job = httpx.post(f"{serve.base}/v1/evaluations", json=body, headers=headers, timeout=30).json()["id"]
    wait_for(
        lambda: httpx.get(f"{serve.base}/v1/evaluations/{job}", headers=headers, timeout=10).json()["progress"] > 0,
        300,
        "the job to start",
    )
    from harvest_store.db import Database

    db = Database(serve.env["HARVEST_DATABASE_URL"], pool_size=1)

    def holder() -> int | None:  # the job's worker, once its heartbeat has named the job
        with db.read() as conn:
            return conn.execute(text("SELECT pid FROM worker_heartbeats WHERE current_job = :j"), {"j": job}).scalar()

    wait_for(lambda: holder() is not None, 60, "the job's worker to show in its heartbeat")
    victim = holder()
    db.dispose()
    assert victim is not None
    os.kill(victim, signal.SIGKILL)
    killed = time.time()
    recovered = wait_for(
        lambda: next(j for j in serve.job_rows() if j["id"] == job)["attempts"] == 2, 300, "the job to be claimed again"
    )
    row = next(j for j in serve.job_rows() if j["id"] == job)
    httpx.post(f"{serve.base}/v1/evaluations/{job}/cancel", headers=headers, timeout=10)
    return {
        "lease_seconds": 30,
        "seconds_until_claimed_again": round(recovered, 2),
        "second_attempt_started_after_kill_s": round(row["started_at"] - killed, 2),
        "reclaims": row["reclaims"],
    }


def phase_kill_api(serve: Serve, token: str, policy: str, n: int) -> dict[str, Any]:
    import threading

    accepted: dict[str, str] = {}
    non_2xx: list[int] = []
    transport_errors = 0

    def submitter() -> None:
        nonlocal transport_errors
        with httpx.Client(base_url=serve.base, headers={"Authorization": f"Bearer {token}"}, timeout=10) as client:
            for i in range(n):
                deadline = time.monotonic() + 180
                while time.monotonic() < deadline:
                    try:
                        r = client.post(
                            "/v1/evaluations",
                            json={
                                "scenario": "preset:paper-4-targets",
                                "policy": policy,
                                "seed": 5000 + i,
                                "episodes": 1,
                            },
                            headers={"Idempotency-Key": f"kill-api-{i}"},
                        )
                    except httpx.TransportError:
                        transport_errors += 1
                        time.sleep(0.05)
                        continue
                    if r.status_code != 202:
                        non_2xx.append(r.status_code)
                        time.sleep(0.05)
                        continue
                    accepted[f"kill-api-{i}"] = r.json()["id"]
                    break

    thread = threading.Thread(target=submitter)
    thread.start()
    wait_for(lambda: len(accepted) >= n // 4, 120, "some submissions")
    serve.kill()
    down = time.monotonic()
    serve.start()
    restart_s = time.monotonic() - down
    thread.join(timeout=600)
    ids = set(accepted.values())
    wait_for(
        lambda: sum(1 for j in serve.job_rows() if j["id"] in ids and j["status"] == "succeeded") == len(ids),
        1200,
        "the jobs to finish",
    )
    rows = [j for j in serve.job_rows() if j["id"] in ids]
    return {
        "submitted": n,
        "accepted": len(accepted),
        "distinct_jobs": len(ids),
        "non_202_answers": sorted(set(non_2xx)),
        "transport_errors_during_outage": transport_errors,
        "restart_seconds": round(restart_s, 1),
        "succeeded": sum(j["status"] == "succeeded" for j in rows),
    }


def phase_slow_clients(serve: Serve, token: str, n: int) -> dict[str, Any]:
    socks = []
    started = time.monotonic()
    for i in range(n):
        s = socket.create_connection(("127.0.0.1", serve.port), timeout=10)
        if i % 2:  # headers that never finish
            s.sendall(b"POST /v1/scenarios HTTP/1.1\r\nHost: x\r\n")
        else:  # a body shorter than declared
            s.sendall(
                (
                    f"POST /v1/scenarios HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\nContent-Type: "
                    f"application/json\r\nContent-Length: 1000\r\n\r\n{{"
                ).encode()
            )
        socks.append(s)
    t0 = time.monotonic()
    ok = httpx.get(f"{serve.base}/healthz", timeout=30).status_code
    healthz_latency = time.monotonic() - t0
    open_socks = {s.fileno(): s for s in socks}
    statuses: dict[str, int] = {}
    deadline = time.monotonic() + 60
    while open_socks and time.monotonic() < deadline:
        readable, _, _ = select.select(list(open_socks.values()), [], [], 1.0)
        for sock in readable:
            try:
                data = sock.recv(65536)
            except OSError:
                data = b""
            if data.startswith(b"HTTP/1.1 "):
                status = data.split()[1].decode()
                statuses[status] = statuses.get(status, 0) + 1
            if not data:  # closed by the server
                del open_socks[sock.fileno()]
    closed_after = time.monotonic() - started
    for s in socks:
        s.close()
    return {
        "connections": n,
        "closed_by_server": n - len(open_socks),
        "seconds_until_all_closed": round(closed_after, 1),
        "answers": statuses,
        "healthz_status_meanwhile": ok,
        "healthz_latency_s": round(healthz_latency, 3),
        "timeouts_s": 5,
    }


def hostile_phases(serve: Serve, token: str, args: argparse.Namespace) -> dict[str, Any]:
    """Issue 28's cases (benchmarks/hostile_cases.py), as phases; each skipped with its reason
    where this run cannot have it."""
    import hostile_cases as cases

    def db_restart() -> dict[str, Any]:
        if args.database is None:
            return {"skipped": "SQLite: no server to restart (run with --database postgresql+psycopg://...)"}
        if not args.restart_postgres:
            return {"skipped": "restarts PostgreSQL: pass --restart-postgres"}
        return cases.db_restart(serve.base, serve.port, token)

    def full_disk() -> dict[str, Any]:
        from harvest_core.policies.bundle import bundle_bytes
        from harvest_core.policies.network import init_bundle
        from harvest_core.sim.scenario import PRESETS

        return cases.full_disk(REPO, bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=0)))

    return {
        "silent-sockets": lambda: cases.silent_sockets(serve.base, serve.port, args.silent_sockets),
        "db-restart": db_restart,
        "full-disk": full_disk,
        "metrics-cardinality": lambda: cases.metrics_cardinality(serve.base, METRICS_TOKEN, args.metrics_requests),
        "cookie-fuzz": lambda: cases.cookie_fuzz(serve.port, args.cookie_requests),
        "session-after-signout": lambda: cases.session_after_signout(serve.base, token),
        "zip-bomb": lambda: cases.zip_bomb(REPO, int(args.bomb_gib * 2**30)),
        "bad-zips": lambda: cases.bad_zips(REPO),
        "overflowing-policy": lambda: cases.overflowing_policy(serve.base, token),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", default=None, help="a postgresql+psycopg:// URL (default: SQLite in a temp dir)")
    parser.add_argument("--phases", default=",".join(PHASES))
    parser.add_argument("--submissions", type=int, default=200)
    parser.add_argument("--fuzz-examples", type=int, default=20)
    parser.add_argument("--slow-clients", type=int, default=200)
    parser.add_argument("--fuzz-log", type=Path, default=None, help="write schemathesis's output here")
    parser.add_argument("--silent-sockets", type=int, default=1000)
    parser.add_argument("--metrics-requests", type=int, default=2000)
    parser.add_argument("--cookie-requests", type=int, default=400)
    parser.add_argument("--bomb-gib", type=float, default=2.0, help="what the zip bomb inflates to")
    parser.add_argument(
        "--restart-postgres", action="store_true", help="db-restart: really restart PostgreSQL (pg_ctlcluster)"
    )
    args = parser.parse_args()
    phases = args.phases.split(",")
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "benchmarks"))
    with tempfile.TemporaryDirectory(prefix="harvest-reliability-") as tmp:
        serve = Serve(Path(tmp), args.database, workers=2)
        serve.cli("db", "upgrade")
        token = serve.cli("apikey", "create", "--name", "reliability").strip()
        serve.start()
        figures: dict[str, Any] = {"database": "postgresql" if args.database else "sqlite", "cpus": os.cpu_count()}
        try:
            policy = _upload(serve, token)
            runs = {
                "fuzz": lambda: phase_fuzz(serve, token, args.fuzz_examples, args.fuzz_log),
                "submit": lambda: phase_submit(serve, token, policy, args.submissions),
                "kill-worker": lambda: phase_kill_worker(serve, token, policy),
                "kill-api": lambda: phase_kill_api(serve, token, policy, 60),
                "slow-clients": lambda: phase_slow_clients(serve, token, args.slow_clients),
                **hostile_phases(serve, token, args),
            }
            for name in (p for p in PHASES if p in phases):
                try:
                    figures[name] = runs[name]()
                except (Exception, SystemExit) as exc:  # one phase's failure is a figure too
                    figures[name] = {"error": f"{type(exc).__name__}: {exc}"}
                print(json.dumps({name: figures[name]}), file=sys.stderr, flush=True)
            metrics = httpx.get(
                f"{serve.base}/metrics", headers={"Authorization": f"Bearer {METRICS_TOKEN}"}, timeout=30
            ).text
            figures["metrics_5xx_lines"] = [
                line for line in metrics.splitlines() if 'status="5' in line and "_count" in line
            ]
            logs = "".join(p.read_text(errors="replace") for p in Path(tmp).glob("serve-*.log"))
            figures["tracebacks_in_logs"] = logs.count("Traceback")
        finally:
            serve.stop()
    print(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
