"""A Table II-style protocol through the API versus the command line: what the service adds.

    .venv/bin/python benchmarks/api_e2e.py
    .venv/bin/python benchmarks/api_e2e.py --attacks uniform pgd --epsilons 0.025 0.05 --episodes 100

Runs `harvest evaluate` once (a fresh process, as a researcher would) and the same request
through a `harvest serve` stack (the API and one warm worker on SQLite in a temporary folder):
upload the policy, POST the evaluation, poll its Location every 0.1 s until it succeeds. Prints
JSON: both wall times, the worker's own run time (finished_at - started_at of the job), the
API's overhead (API wall time minus that run time: queueing, claiming, storing and polling),
and whether the two reports are identical. Goal (issue 4): the API adds < 2 s.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
HARVEST = [sys.executable, "-m", "harvest_cli.main"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _seconds(start: str, end: str) -> float:
    return (datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="preset:paper-4-targets")
    p.add_argument("--policy", type=Path, default=ROOT / "policies" / "paper-4-targets.safetensors")
    p.add_argument("--attacks", nargs="+", default=["uniform", "pgd"])
    p.add_argument("--epsilons", nargs="+", type=float, default=[0.025, 0.05])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="harvest-e2e-") as tmp:
        env = {
            **os.environ,
            "HARVEST_DATABASE_URL": f"sqlite:///{Path(tmp) / 'e2e.db'}",
            "HARVEST_DATA_DIR": str(Path(tmp) / "data"),
        }
        t0 = time.perf_counter()
        cli = subprocess.run(
            [
                *HARVEST,
                "evaluate",
                "--scenario",
                args.scenario,
                "--policy",
                str(args.policy),
                "--attack",
                *args.attacks,
                "--epsilon",
                *map(str, args.epsilons),
                "--episodes",
                str(args.episodes),
                "--seed",
                str(args.seed),
                "--quiet",
            ],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        cli_wall = time.perf_counter() - t0
        token = subprocess.run(
            [*HARVEST, "apikey", "create", "--name", "bench"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        serve = subprocess.Popen(
            [*HARVEST, "serve", "--port", str(port), "--workers", "1"],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30) as client:
                deadline = time.monotonic() + 120
                while True:  # warm: the API answers and the worker has imported torch and polls
                    try:
                        if client.get("/readyz").json().get("live_workers") == 1:
                            break
                    except (httpx.TransportError, ValueError):
                        pass
                    if time.monotonic() > deadline:
                        raise SystemExit("the service did not start")
                    time.sleep(0.2)
                t0 = time.perf_counter()
                policy = client.post(
                    "/v1/policies", files={"file": (args.policy.name, args.policy.read_bytes())}
                ).json()["id"]
                request = {
                    "scenario": args.scenario,
                    "policy": policy,
                    "attacks": args.attacks,
                    "epsilons": args.epsilons,
                    "episodes": args.episodes,
                    "seed": args.seed,
                }
                location = client.post("/v1/evaluations", json=request).headers["location"]
                while (job := client.get(location).json())["status"] in ("queued", "running"):
                    time.sleep(0.1)
                api_wall = time.perf_counter() - t0
        finally:
            serve.terminate()
            serve.wait(timeout=60)
    if job["status"] != "succeeded":
        raise SystemExit(f"the evaluation {job['status']}: {job['error']}")
    run = _seconds(job["started_at"], job["finished_at"])
    print(
        json.dumps(
            {
                "protocol": {
                    "scenario": args.scenario,
                    "policy": args.policy.name,
                    "attacks": args.attacks,
                    "epsilons": args.epsilons,
                    "episodes": args.episodes,
                },
                "cli_wall_s": round(cli_wall, 2),
                "api_wall_s": round(api_wall, 2),
                "worker_run_s": round(run, 2),
                "api_overhead_s": round(api_wall - run, 2),
                "reports_identical": job["result"] == json.loads(cli.stdout),
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
