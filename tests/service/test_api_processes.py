"""The service as it runs: uvicorn and worker processes on one SQLite database.

200 concurrent submissions; the API killed and restarted under a stream of submissions; and
`harvest serve` end to end with harvest_core, a killed worker, and a clean Ctrl-C."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

from harvest_store.db import Database
from service.auth import create_key
from tests.service.api_helpers import bearer, long_evaluation
from workers.store import JobStore

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(predicate: Callable[[], bool], timeout: float, what: str, logs: Callable[[], str] = str) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if predicate():
                return
        except (httpx.TransportError, KeyError, ValueError):
            pass  # not up yet
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}\n{logs()[-4000:]}")
        time.sleep(0.1)


class Stack:
    """API and worker processes sharing one database and data dir; logs kept for inspection."""

    def __init__(self, tmp_path: Path, **env: str) -> None:
        self.tmp_path = tmp_path
        self.url = f"sqlite:///{tmp_path / 'harvest.db'}"
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "HARVEST_DATABASE_URL": self.url,
            "HARVEST_DATA_DIR": str(tmp_path / "data"),
            "HARVEST_POLL_SECONDS": "0.05",
            "PYTHONPATH": str(REPO),
            **env,
        }
        self.procs: list[subprocess.Popen[bytes]] = []

    def spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.tmp_path / f"{name}-{len(self.procs)}.log", "wb")  # noqa: SIM115 - lives with the process
        proc = subprocess.Popen([sys.executable, *args], env=self.env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def api(self) -> subprocess.Popen[bytes]:
        proc = self.spawn(
            "api",
            "-m",
            "uvicorn",
            "--factory",
            "service.main:create_app",
            "--port",
            str(self.port),
            "--log-level",
            "warning",
        )
        _wait_for(lambda: httpx.get(f"{self.base}/readyz", timeout=2).status_code == 200, 120, "the API", self.logs)
        return proc

    def worker(self, run_job: str) -> subprocess.Popen[bytes]:
        return self.spawn("worker", "-m", "workers", "--run-job", run_job)

    def logs(self) -> str:
        return "".join(f"== {p.name}\n{p.read_text(errors='replace')}" for p in sorted(self.tmp_path.glob("*.log")))

    def token(self) -> str:
        db = Database(self.url)
        try:
            return create_key(db, "e2e")[1]
        finally:
            db.dispose()

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    s = Stack(tmp_path, FAKE_JOB_LOG=str(tmp_path / "executions.log"), FAKE_JOB_SECONDS="0.01")
    (tmp_path / "executions.log").touch()
    yield s
    s.stop()


def _upload(base: str, token: str, data: bytes) -> str:
    response = httpx.post(
        f"{base}/v1/policies", files={"file": ("p.safetensors", data)}, headers=bearer(token), timeout=30
    )
    assert response.status_code == 201, response.text
    return response.json()["id"]


def _executions(tmp_path: Path) -> Counter[str]:
    return Counter(line.split()[0] for line in (tmp_path / "executions.log").read_text().splitlines())


def test_200_concurrent_submissions(stack: Stack, policy_bytes: bytes, tmp_path: Path) -> None:
    stack.api()
    token = stack.token()
    policy = _upload(stack.base, token, policy_bytes)
    for _ in range(2):
        stack.worker("tests.workers.fake_jobs:record")

    async def submit_all() -> list[httpx.Response]:
        limits = httpx.Limits(max_connections=200, max_keepalive_connections=200)
        async with httpx.AsyncClient(base_url=stack.base, headers=bearer(token), limits=limits, timeout=60) as client:
            body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 1}
            return await asyncio.gather(*(client.post("/v1/evaluations", json=body | {"seed": i}) for i in range(200)))

    responses = asyncio.run(submit_all())
    assert Counter(r.status_code for r in responses) == {202: 200}, [r.text for r in responses if r.status_code != 202][
        :3
    ]
    ids = {r.json()["id"] for r in responses}
    assert len(ids) == 200
    store = JobStore(Database(stack.url))
    _wait_for(lambda: store.metrics.counts_by_status()["succeeded"] == 200, 180, "200 jobs to succeed", stack.logs)
    assert _executions(tmp_path) == Counter({str(i): 1 for i in range(200)})
    assert "database is locked" not in stack.logs()
    store.db.dispose()


def test_nothing_accepted_is_lost_when_the_api_dies(stack: Stack, policy_bytes: bytes, tmp_path: Path) -> None:
    api = stack.api()
    token = stack.token()
    policy = _upload(stack.base, token, policy_bytes)
    stack.worker("tests.workers.fake_jobs:record")
    n = 60
    accepted: dict[str, str] = {}

    def submitter() -> None:
        with httpx.Client(base_url=stack.base, headers=bearer(token), timeout=10) as client:
            for i in range(n):
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:  # retry through the outage, same key
                    try:
                        r = client.post(
                            "/v1/evaluations",
                            json={"scenario": "preset:paper-4-targets", "policy": policy, "seed": i, "episodes": 1},
                            headers={"Idempotency-Key": f"sub-{i}"},
                        )
                    except httpx.TransportError:
                        time.sleep(0.05)
                        continue
                    assert r.status_code == 202, r.text  # never a 5xx, even mid-restart
                    accepted[f"sub-{i}"] = r.json()["id"]
                    break

    thread = threading.Thread(target=submitter)
    thread.start()
    _wait_for(lambda: len(accepted) >= 15, 60, "some submissions")
    api.send_signal(signal.SIGKILL)  # no graceful shutdown: only what was committed survives
    api.wait()
    stack.api()
    thread.join(timeout=180)
    assert len(accepted) == n
    assert len(set(accepted.values())) == n  # a retry after the crash did not create a second job
    with httpx.Client(base_url=stack.base, headers=bearer(token), timeout=10) as client:
        for job_id in accepted.values():
            assert client.get(f"/v1/evaluations/{job_id}").status_code == 200
        listed = client.get("/v1/evaluations?limit=200").json()["items"]
    assert {j["id"] for j in listed} == set(accepted.values())  # and no stray ones
    store = JobStore(Database(stack.url))
    _wait_for(lambda: store.metrics.counts_by_status()["succeeded"] == n, 120, "all jobs to succeed", stack.logs)
    assert _executions(tmp_path) == Counter({str(i): 1 for i in range(n)})
    store.db.dispose()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_harvest_serve_end_to_end(tmp_path: Path, policy_bytes: bytes) -> None:
    """What the README walks through, with the real harvest_core, and a worker killed midway."""
    stack = Stack(tmp_path, HARVEST_LEASE_SECONDS="3")
    created = subprocess.run(
        [sys.executable, "-m", "harvest_cli.main", "apikey", "create", "--name", "e2e", "--create-database"],
        env=stack.env,
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    token = created.stdout.strip()
    assert created.stdout == token + "\n" and token.startswith("hvst_")
    serve = stack.spawn("serve", "-m", "harvest_cli.main", "serve", "--port", str(stack.port), "--workers", "2")
    store = JobStore(Database(stack.url))
    try:
        _wait_for(
            lambda: httpx.get(f"{stack.base}/readyz", timeout=2).json()["live_workers"] == 2,
            120,
            "serve and 2 workers",
            stack.logs,
        )
        assert f"http://127.0.0.1:{stack.port}" in stack.logs()
        with store.db.read() as conn:
            pids = [row[0] for row in conn.exec_driver_sql("SELECT pid FROM worker_heartbeats")]
        os.kill(pids[0], signal.SIGKILL)
        _wait_for(
            lambda: len({*store_pids(store)} - {pids[0]}) == 2, 60, "the supervisor to replace the worker", stack.logs
        )

        policy = _upload(stack.base, token, policy_bytes)
        request = {
            "scenario": "preset:paper-4-targets",
            "policy": policy,
            "attacks": ["uniform"],
            "epsilons": [0.05],
            "episodes": 4,
            "seed": 1,
        }
        response = httpx.post(f"{stack.base}/v1/evaluations", json=request, headers=bearer(token))
        assert response.status_code == 202
        location = stack.base + response.headers["location"]
        _wait_for(
            lambda: httpx.get(location, headers=bearer(token)).json()["status"] == "succeeded",
            120,
            "the evaluation",
            stack.logs,
        )
        report = httpx.get(location, headers=bearer(token)).json()["result"]
        (tmp_path / "p.safetensors").write_bytes(policy_bytes)
        cli = subprocess.run(
            [
                sys.executable,
                "-m",
                "harvest_cli.main",
                "evaluate",
                "--scenario",
                "preset:paper-4-targets",
                "--policy",
                str(tmp_path / "p.safetensors"),
                "--attack",
                "uniform",
                "--epsilon",
                "0.05",
                "--episodes",
                "4",
                "--seed",
                "1",
                "--quiet",
            ],
            env=stack.env,
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        )
        assert report == json.loads(cli.stdout)
        live = store_pids(store) - {pids[0]}
    finally:
        serve.send_signal(signal.SIGINT)  # Ctrl-C
        code = serve.wait(timeout=60)
    assert code == 0, stack.logs()
    assert not any(_alive(pid) for pid in live)  # the supervisor stopped its workers
    assert store_pids(store) <= {pids[0]}  # each removed its row; only the killed one's is left
    store.db.dispose()


def test_harvest_serve_sigterm_gives_the_running_job_back(tmp_path: Path, policy_bytes: bytes) -> None:
    """SIGTERM (systemd, docker stop): the API stops, then the supervisor stops its worker,
    whose real evaluation is asked to stop after the grace period and released, not lost."""
    stack = Stack(tmp_path, HARVEST_GRACE_SECONDS="1")
    token = subprocess.run(
        [sys.executable, "-m", "harvest_cli.main", "apikey", "create", "--name", "term", "--create-database"],
        env=stack.env,
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    serve = stack.spawn("serve", "-m", "harvest_cli.main", "serve", "--port", str(stack.port), "--workers", "1")
    store = JobStore(Database(stack.url))
    try:
        _wait_for(
            lambda: httpx.get(f"{stack.base}/readyz", timeout=2).json()["live_workers"] == 1,
            120,
            "serve and its worker",
            stack.logs,
        )
        policy = _upload(stack.base, token, policy_bytes)
        # Far longer than the 1 s grace, and stopped within a step (see long_evaluation).
        request = long_evaluation(policy)
        location = (
            stack.base
            + httpx.post(f"{stack.base}/v1/evaluations", json=request, headers=bearer(token)).headers["location"]
        )
        _wait_for(
            lambda: httpx.get(location, headers=bearer(token)).json()["progress"] > 0,
            120,
            "the evaluation to start",
            stack.logs,
        )
        worker_pids = store_pids(store)
    finally:
        serve.send_signal(signal.SIGTERM)
        code = serve.wait(timeout=60)
    assert code == 0, stack.logs()
    assert not any(_alive(pid) for pid in worker_pids)
    job = store.get(store_owner(store), location.rsplit("/", 1)[1])
    assert (job.status.value, job.attempts, job.result) == ("queued", 0, None), stack.logs()
    logs = stack.logs()
    assert (
        "released to the queue" in logs and "has not stopped" not in logs and "killing it" not in logs
    )  # the core stopped it
    store.db.dispose()


def store_owner(store: JobStore) -> str:
    with store.db.read() as conn:
        return conn.exec_driver_sql("SELECT owner FROM jobs").scalar_one()


def store_pids(store: JobStore) -> set[int]:
    with store.db.read() as conn:
        return {row[0] for row in conn.exec_driver_sql("SELECT pid FROM worker_heartbeats")}


def test_serve_refuses_an_unsupported_database(tmp_path: Path) -> None:
    env = {**os.environ, "HARVEST_DATABASE_URL": "mysql://nope", "HARVEST_DATA_DIR": str(tmp_path)}
    run = subprocess.run(
        [sys.executable, "-m", "harvest_cli.main", "serve", "--port", str(_free_port())],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "unsupported database" in run.stderr


def _api_processes(pid: int) -> list[int]:
    """The uvicorn processes `harvest serve --api-workers N` spawned (Linux /proc)."""
    found = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                found.append(int(child))
        except OSError:  # it has just exited
            continue
    return found


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts processes through Linux /proc")
def test_harvest_serve_api_workers_runs_several_api_processes(tmp_path: Path) -> None:
    """--api-workers 2: two API processes on the one port, one replaced when it dies, all
    stopped by SIGTERM with the serve process."""
    stack = Stack(tmp_path)
    serve = stack.spawn(
        "serve", "-m", "harvest_cli.main", "serve", "--port", str(stack.port), "--workers", "0", "--api-workers", "2"
    )
    try:
        _wait_for(
            lambda: (
                len(_api_processes(serve.pid)) == 2 and httpx.get(f"{stack.base}/readyz", timeout=2).status_code == 200
            ),
            120,
            "serve and 2 API processes",
            stack.logs,
        )
        token = stack.token()  # serve has migrated the database
        first = _api_processes(serve.pid)
        os.kill(first[0], signal.SIGKILL)
        _wait_for(
            lambda: len(set(_api_processes(serve.pid)) - {first[0]}) == 2,
            120,
            "uvicorn to replace the API process",
            stack.logs,
        )
        for _ in range(8):  # fresh connections, spread over the processes by the kernel
            assert httpx.get(f"{stack.base}/v1/evaluations", headers=bearer(token)).status_code == 200
        api = _api_processes(serve.pid)
    finally:
        serve.send_signal(signal.SIGTERM)
        code = serve.wait(timeout=60)
    assert code == 0, stack.logs()
    assert not any(_alive(pid) for pid in api)
