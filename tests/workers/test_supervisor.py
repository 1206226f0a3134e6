"""The supervisor restarts dead workers and stops the rest in order."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select

from harvest_store.db import Database
from harvest_store.tables import jobs
from service.migrate import upgrade
from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus
from workers.store import JobStore
from workers.supervisor import Supervisor

SLEEPER = [
    sys.executable,
    "-c",
    "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0)); time.sleep(120)",
]


def _wait(predicate, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_dead_workers_are_replaced_and_stop_ends_them_all() -> None:
    sup = Supervisor(2, command=SLEEPER, grace_seconds=5, check_interval=0.05)
    sup.start()
    try:
        _wait(lambda: len(sup.pids) == 2)
        victim = sup.pids[0]
        os.kill(victim, signal.SIGKILL)
        _wait(lambda: len(sup.pids) == 2 and victim not in sup.pids)
        assert sup.slots[0].restarts + sup.slots[1].restarts == 1
    finally:
        procs = [s.proc for s in sup.slots]
        sup.stop()
    # Ended by SIGTERM (handled, or before the handler was installed), never by SIGKILL.
    assert all(p is not None and p.poll() in (0, -signal.SIGTERM) for p in procs)
    assert sup.pids == []


def test_a_crash_looping_worker_is_restarted_with_backoff() -> None:
    sup = Supervisor(1, command=[sys.executable, "-c", "raise SystemExit(3)"], check_interval=0.05)
    started = time.monotonic()
    sup.start()
    try:
        _wait(lambda: sup.slots[0].restarts >= 2, 60)
        elapsed = time.monotonic() - started
    finally:
        sup.stop()
    # Backoff 1 s then 2 s: the second restart cannot come sooner than 3 s after the start
    # (without backoff it would come within a fraction of a second). A lower bound on elapsed
    # time holds however slowly a loaded machine runs.
    assert elapsed >= 3.0


# -- issue 12, defect 11: a dead worker's job is released at once, a frozen one by its lease --

REPO = Path(__file__).resolve().parents[2]
OWNER = "key_a"


def _worker_env(url: str, tmp_path: Path, **extra: str) -> dict[str, str]:
    return {
        **os.environ,
        "HARVEST_DATABASE_URL": url,
        "HARVEST_DATA_DIR": str(tmp_path / "data"),
        "HARVEST_POLL_SECONDS": "0.05",
        "PYTHONPATH": str(REPO),
        **extra,
    }


def _reclaims(store: JobStore, job_id: str) -> int:
    with store.db.read() as conn:
        return conn.execute(select(jobs.c.reclaims).where(jobs.c.id == job_id)).scalar_one()


@pytest.mark.slow
def test_a_killed_workers_job_is_released_at_once_not_after_its_lease(db_url: str, tmp_path: Path) -> None:
    store = JobStore(Database(db_url))
    hold = tmp_path / "hold"  # parks the job a fifth of the way (fake_jobs._hold) until the kill
    hold.touch()
    env = _worker_env(db_url, tmp_path, HARVEST_LEASE_SECONDS="120", FAKE_JOB_SECONDS="4", FAKE_JOB_HOLD=str(hold))
    sup = Supervisor(
        2,
        command=[sys.executable, "-m", "workers", "--run-job", "tests.workers.fake_jobs:slow"],
        env=env,
        check_interval=0.1,
        store=store,
    )
    sup.start()
    try:
        _wait(lambda: store.registry.live(within_seconds=60) == 2, 120)
        job_id = store.enqueue(owner=OWNER, payload=make_payload(5))[0].id
        _wait(lambda: store.get(OWNER, job_id).progress >= 0.2, 120)
        first = store.get(OWNER, job_id)
        with store.db.read() as conn:
            lease_lapses_at = conn.execute(select(jobs.c.lease_expires_at).where(jobs.c.id == job_id)).scalar_one()
        os.kill(next(s.proc.pid for s in sup.slots if s.worker_id == first.worker_id), signal.SIGKILL)
        hold.unlink()
        _wait(lambda: store.get(OWNER, job_id).attempts == 2, 60)
        # Claimed again by the other worker once the supervisor saw its child die, not after
        # the dead worker's 120 s lease lapsed (database clock on both sides).
        assert store.get(OWNER, job_id).started_at < lease_lapses_at
        _wait(lambda: store.get(OWNER, job_id).status.terminal, 60)
    finally:
        sup.stop()
    job = store.get(OWNER, job_id)
    assert (job.status, job.attempts, _reclaims(store, job_id)) == (JobStatus.SUCCEEDED, 2, 1)
    assert job.worker_id != first.worker_id
    store.db.dispose()


@pytest.mark.slow
def test_a_frozen_worker_is_still_caught_by_its_lease(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'frozen.db'}"
    upgrade(url)
    store = JobStore(Database(url))
    env = _worker_env(url, tmp_path, HARVEST_LEASE_SECONDS="3", FAKE_JOB_SECONDS="3")
    sup = Supervisor(
        2,
        command=[sys.executable, "-m", "workers", "--run-job", "tests.workers.fake_jobs:slow"],
        env=env,
        check_interval=0.1,
        store=store,
    )
    sup.start()
    frozen = None
    try:
        _wait(lambda: store.registry.live(within_seconds=30) == 2, 120)
        job_id = store.enqueue(owner=OWNER, payload=make_payload(6))[0].id
        _wait(lambda: store.get(OWNER, job_id).progress > 0, 60)
        holder = store.get(OWNER, job_id).worker_id
        frozen = next(s.proc for s in sup.slots if s.worker_id == holder)
        os.kill(frozen.pid, signal.SIGSTOP)
        _wait(lambda: store.get(OWNER, job_id).attempts == 2, 60)  # the other worker, after the lease
        _wait(lambda: store.get(OWNER, job_id).status.terminal, 60)
    finally:
        if frozen is not None:
            os.kill(frozen.pid, signal.SIGCONT)
        sup.stop()
    job = store.get(OWNER, job_id)
    assert (job.status, job.attempts) == (JobStatus.SUCCEEDED, 2) and job.worker_id != holder
    store.db.dispose()
