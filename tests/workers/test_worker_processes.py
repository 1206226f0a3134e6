"""Worker processes against one database: a claim race, a worker killed mid-job."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from harvest_store.db import Database
from harvest_store.tables import jobs
from tests.workers.fake_jobs import deterministic_result
from tests.workers.job_helpers import make_payload
from workers.jobs import JobPayload, JobStatus
from workers.store import JobStore

pytestmark = pytest.mark.slow
OWNER = "key_a"
REPO = Path(__file__).resolve().parents[2]


class Workers:
    """Starts `python -m workers` processes with a fake job; kills what is left at the end."""

    def __init__(self, url: str, tmp_path: Path, **env: str) -> None:
        self.tmp_path = tmp_path
        self.env = {
            **os.environ,
            "HARVEST_DATABASE_URL": url,
            "HARVEST_DATA_DIR": str(tmp_path / "data"),
            "HARVEST_POLL_SECONDS": "0.05",
            "PYTHONPATH": str(REPO),
            **env,
        }
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, run_job: str) -> subprocess.Popen[bytes]:
        log = open(self.tmp_path / f"worker-{len(self.procs)}.log", "wb")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(
            [sys.executable, "-m", "workers", "--run-job", run_job],
            env=self.env,
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        self.procs.append(proc)
        return proc

    def logs(self) -> str:
        return "".join(p.read_text(errors="replace") for p in sorted(self.tmp_path.glob("worker-*.log")))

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
def workers_factory(tmp_path: Path) -> Iterator[Callable[..., Workers]]:
    made: list[Workers] = []

    def make(url: str, **env: str) -> Workers:
        made.append(Workers(url, tmp_path, **env))
        return made[-1]

    yield make
    for w in made:
        w.stop()


def _wait_for(predicate: Callable[[], bool], timeout: float, what: str, logs: Callable[[], str] = str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}\n{logs()[-4000:]}")
        time.sleep(0.1)


def test_many_workers_claim_each_job_exactly_once(
    db_url: str, tmp_path: Path, workers_factory: Callable[..., Workers]
) -> None:
    store = JobStore(Database(db_url))
    log = tmp_path / "executions.log"
    log.touch()
    pool = workers_factory(db_url, FAKE_JOB_LOG=str(log), FAKE_JOB_SECONDS="0.01")
    n_workers, n_jobs = 4, 60
    for _ in range(n_workers):
        pool.start("tests.workers.fake_jobs:record")
    # All of them polling before the jobs appear, so that they race for the same rows.
    _wait_for(lambda: store.registry.live(within_seconds=30) == n_workers, 120, "workers to start", pool.logs)
    ids = [store.enqueue(owner=OWNER, payload=make_payload(i))[0].id for i in range(n_jobs)]
    _wait_for(lambda: store.metrics.counts_by_status()["succeeded"] == n_jobs, 120, "all jobs to succeed", pool.logs)
    runs = Counter(line.split()[0] for line in log.read_text().splitlines())
    assert runs == Counter({str(i): 1 for i in range(n_jobs)})  # each ran once, none skipped
    for i, job_id in enumerate(ids):
        job = store.get(OWNER, job_id)
        assert job.attempts == 1 and job.result == deterministic_result(make_payload(i))
    pids = {line.split()[1] for line in log.read_text().splitlines()}
    assert len(pids) > 1, "one worker did all the work: no race was exercised"
    assert "database is locked" not in pool.logs()
    store.db.dispose()


def _lease_expires_at(store: JobStore, job_id: str) -> float:
    with store.db.read() as conn:
        return conn.execute(select(jobs.c.lease_expires_at).where(jobs.c.id == job_id)).scalar_one()


def _kill_mid_job_then_recover(
    store: JobStore, pool: Workers, payload: JobPayload, run_job: str, timeout: float = 180
) -> dict:
    """Kills the worker while its job is parked a fifth of the way (fake_jobs._hold: no race
    with the job finishing first), then lets a second worker take the job over."""
    hold = pool.tmp_path / "hold"
    hold.touch()
    pool.env["FAKE_JOB_HOLD"] = str(hold)
    job_id = store.enqueue(owner=OWNER, payload=payload)[0].id
    first = pool.start(run_job)
    _wait_for(lambda: store.get(OWNER, job_id).progress >= 0.2, timeout, "the job to be under way", pool.logs)
    first.send_signal(signal.SIGKILL)
    first.wait()
    assert store.get(OWNER, job_id).status is JobStatus.RUNNING  # nobody has noticed yet
    lapses_at = _lease_expires_at(store, job_id)  # final: nobody renews a dead worker's lease
    hold.unlink()
    pool.start(run_job)
    _wait_for(lambda: store.get(OWNER, job_id).status.terminal, timeout, "the job to finish", pool.logs)
    job = store.get(OWNER, job_id)
    assert job.status is JobStatus.SUCCEEDED, job.error
    assert job.attempts == 2
    # The second attempt could only start once the first one's lease had lapsed (both times
    # by the database's clock).
    assert job.started_at >= lapses_at
    return job.result


def test_killed_worker_job_is_finished_by_another(
    db_url: str, tmp_path: Path, workers_factory: Callable[..., Workers]
) -> None:
    store = JobStore(Database(db_url))
    pool = workers_factory(db_url, HARVEST_LEASE_SECONDS="2", FAKE_JOB_SECONDS="4")
    payload = make_payload(7)
    result = _kill_mid_job_then_recover(store, pool, payload, "tests.workers.fake_jobs:slow")
    assert result == deterministic_result(payload)
    store.db.dispose()


def test_killed_worker_real_evaluation_matches_a_clean_run(
    tmp_path: Path, workers_factory: Callable[..., Workers]
) -> None:
    """The same, through harvest_core's real evaluate: the report after the crash and the
    retry is identical to one from an uninterrupted run."""
    from harvest_core.policies.bundle import bundle_bytes
    from harvest_core.policies.network import init_bundle
    from harvest_core.sim.scenario import PRESETS, scenario_sha256
    from harvest_store.blobs import DatabaseBlobs
    from service.migrate import upgrade
    from workers.runner import run_evaluation

    url = f"sqlite:///{tmp_path / 'real.db'}"
    upgrade(url)
    scenario = PRESETS["paper-4-targets"]
    data = bundle_bytes(init_bundle(scenario, seed=3))
    bundle_sha = __import__("hashlib").sha256(data).hexdigest()
    blobs = DatabaseBlobs(Database(url))
    blobs.put(bundle_sha, data)
    payload = JobPayload(
        scenario=scenario.model_dump(mode="json"),
        scenario_ref="preset:paper-4-targets",
        scenario_sha256=scenario_sha256(scenario),
        policy_id="po_" + "0" * 24,
        policy_sha256=bundle_sha,
        attacks=["uniform"],
        epsilons=[0.05],
        episodes=8,
        seed=11,
    )
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in every worker process: the same bits need the same reductions
    try:
        clean = run_evaluation(payload, blobs=blobs, progress=lambda f: None, should_cancel=lambda: False)
    finally:
        torch.set_num_threads(threads)
    store = JobStore(Database(url))
    pool = workers_factory(url, HARVEST_LEASE_SECONDS="2", FAKE_JOB_DELAY="0.03")
    assert _kill_mid_job_then_recover(store, pool, payload, "tests.workers.fake_jobs:slow_real") == clean
    store.db.dispose()


def test_sigterm_gives_the_job_back(tmp_path: Path, workers_factory: Callable[..., Workers]) -> None:
    from service.migrate import upgrade

    url = f"sqlite:///{tmp_path / 'term.db'}"
    upgrade(url)
    store = JobStore(Database(url))
    pool = workers_factory(url, HARVEST_GRACE_SECONDS="0", FAKE_JOB_SECONDS="30")
    job_id = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    proc = pool.start("tests.workers.fake_jobs:slow")
    _wait_for(lambda: store.get(OWNER, job_id).progress > 0, 120, "the job to start", pool.logs)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    job = store.get(OWNER, job_id)
    assert (job.status, job.attempts, job.worker_id) == (JobStatus.QUEUED, 0, None)
    assert store.registry.live(within_seconds=60) == 0
    store.db.dispose()
