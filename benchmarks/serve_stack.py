"""`harvest serve` as a subprocess on loopback for the reliability benchmarks
(benchmarks/reliability.py, benchmarks/hostile_cases.py): a free port, a data folder, a metrics
token, and waiting on a condition with a deadline."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
METRICS_TOKEN = "reliability-metrics-token-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate: Any, timeout: float, what: str) -> float:
    start = time.monotonic()
    while True:
        try:
            if predicate():
                return time.monotonic() - start
        except (httpx.TransportError, KeyError, ValueError):
            pass
        if time.monotonic() - start > timeout:
            raise SystemExit(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


class Serve:
    """`harvest serve` with its workers, in a temp dir; restartable."""

    def __init__(self, workdir: Path, database: str | None, workers: int) -> None:
        self.workdir = workdir
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.workers = workers
        self.env = {
            **os.environ,
            "HARVEST_DATABASE_URL": database or f"sqlite:///{workdir / 'harvest.db'}",
            "HARVEST_DATA_DIR": str(workdir / "data"),
            "HARVEST_METRICS_TOKEN": METRICS_TOKEN,
            "HARVEST_POLL_SECONDS": "0.05",
            "HARVEST_BODY_TIMEOUT_SECONDS": "5",
            "HARVEST_HEADER_TIMEOUT_SECONDS": "5",
            "PYTHONPATH": str(REPO),
        }
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0

    def cli(self, *args: str) -> str:
        return subprocess.run(
            [sys.executable, "-m", "harvest_cli.main", *args],
            env=self.env,
            cwd=self.workdir,
            capture_output=True,
            text=True,
            check=True,
        ).stdout

    def start(self, timeout: float = 180) -> None:
        log = open(self.workdir / f"serve-{self.restarts}.log", "wb")  # noqa: SIM115 - lives with the process
        self.restarts += 1
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "harvest_cli.main",
                "serve",
                "--port",
                str(self.port),
                "--workers",
                str(self.workers),
            ],
            env=self.env,
            cwd=self.workdir,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        wait_for(
            lambda: httpx.get(f"{self.base}/readyz", timeout=2).json()["live_workers"] >= self.workers,
            timeout,
            "harvest serve",
        )

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def job_rows(self) -> list[dict[str, Any]]:
        from sqlalchemy import select

        from harvest_store.db import Database
        from harvest_store.tables import jobs

        db = Database(self.env["HARVEST_DATABASE_URL"], pool_size=1)
        try:
            with db.read() as conn:
                return [
                    dict(r._mapping)
                    for r in conn.execute(
                        select(
                            jobs.c.id,
                            jobs.c.status,
                            jobs.c.attempts,
                            jobs.c.reclaims,
                            jobs.c.started_at,
                            jobs.c.worker_id,
                        )
                    )
                ]
        finally:
            db.dispose()

    def worker_pids(self) -> list[int]:
        from harvest_store.db import Database

        db = Database(self.env["HARVEST_DATABASE_URL"], pool_size=1)
        try:
            with db.read() as conn:
                return [r[0] for r in conn.exec_driver_sql("SELECT pid FROM worker_heartbeats")]
        finally:
            db.dispose()
