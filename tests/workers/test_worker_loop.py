"""The worker loop in-process, with injected jobs: outcomes, retries, cancel, shutdown, and a
lost lease."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from job_helpers import make_payload
from sqlalchemy import update

from harvest_core.errors import EvaluationCancelled, EvaluationError
from workers.config import WorkerSettings
from workers.jobs import JobPayload, JobStatus
from workers.store import JobStore
from workers.tables import jobs
from workers.worker import Worker

OWNER = "key_a"


def _settings(tmp_path: Path, **changes: Any) -> WorkerSettings:
    return WorkerSettings(data_dir=tmp_path, lease_seconds=changes.pop("lease_seconds", 3), poll_seconds=0.05, **changes)


def _wait_for(predicate: Callable[[], bool], timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.05)


def _status(store: JobStore, job_id: str) -> JobStatus:
    return store.get(OWNER, job_id).status


def test_success_writes_result_and_progress(store: JobStore, tmp_path: Path) -> None:
    seen: list[float] = []

    def job(payload: JobPayload, *, data_dir: Path, progress: Callable[[float], None], should_cancel: Callable[[], bool]) -> dict[str, Any]:
        assert data_dir == tmp_path
        progress(0.5)
        seen.append(store.get(OWNER, jid).progress)
        return {"episodes": payload.episodes}

    jid = store.enqueue(owner=OWNER, payload=make_payload(3))[0].id
    assert Worker(store, _settings(tmp_path), run_job=job).run_once()
    done = store.get(OWNER, jid)
    assert (done.status, done.result, done.progress, seen) == (JobStatus.SUCCEEDED, {"episodes": 4}, 1.0, [0.5])


def test_bad_request_fails_at_once(store: JobStore, tmp_path: Path) -> None:
    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        raise EvaluationError("unknown attack 'x'")

    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    Worker(store, _settings(tmp_path), run_job=job).run_once()
    failed = store.get(OWNER, jid)
    assert (failed.status, failed.error, failed.attempts) == (JobStatus.FAILED, "unknown attack 'x'", 1)


def test_crashes_are_retried_then_fail_with_the_last_error(store: JobStore, tmp_path: Path) -> None:
    calls = []

    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        calls.append(1)
        raise RuntimeError(f"flaky {len(calls)}")

    jid = store.enqueue(owner=OWNER, payload=make_payload(), max_attempts=3)[0].id
    worker = Worker(store, _settings(tmp_path), run_job=job)
    for _ in range(3):
        assert worker.run_once()
    assert not worker.run_once()  # nothing left to claim
    failed = store.get(OWNER, jid)
    assert failed.status is JobStatus.FAILED and failed.attempts == 3 and len(calls) == 3
    assert failed.error == "attempt 3 failed: RuntimeError: flaky 3"


def _cancellable(started: threading.Event) -> Callable[..., dict[str, Any]]:
    def job(payload: JobPayload, *, should_cancel: Callable[[], bool], **_: Any) -> dict[str, Any]:
        started.set()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if should_cancel():
                raise EvaluationCancelled("stopped")
            time.sleep(0.02)
        return {"ran": "to the end"}

    return job


def test_cancel_stops_a_running_job(store: JobStore, tmp_path: Path) -> None:
    started = threading.Event()
    worker = Worker(store, _settings(tmp_path, lease_seconds=1.5), run_job=_cancellable(started))
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run_once)
    thread.start()
    assert started.wait(10)
    store.request_cancel(OWNER, jid)
    t0 = time.monotonic()
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert _status(store, jid) is JobStatus.CANCELLED
    assert time.monotonic() - t0 < 3  # seen at the next heartbeat (every 0.5 s here)


def test_stop_releases_the_job_after_the_grace_period(store: JobStore, tmp_path: Path) -> None:
    started = threading.Event()
    worker = Worker(store, _settings(tmp_path, grace_seconds=0.3), run_job=_cancellable(started))
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    assert started.wait(10)
    worker.request_stop()  # what SIGTERM does
    thread.join(timeout=10)
    assert not thread.is_alive()
    released = store.get(OWNER, jid)
    assert (released.status, released.attempts) == (JobStatus.QUEUED, 0)
    assert store.live_workers(within_seconds=60) == 0  # it removed its row on the way out


def test_stop_lets_a_short_job_finish(store: JobStore, tmp_path: Path) -> None:
    started = threading.Event()

    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        started.set()
        time.sleep(0.5)
        return {"done": True}

    worker = Worker(store, _settings(tmp_path, grace_seconds=10), run_job=job)
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    store.enqueue(owner=OWNER, payload=make_payload(1))
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    assert started.wait(10)
    worker.request_stop()
    thread.join(timeout=10)
    assert _status(store, jid) is JobStatus.SUCCEEDED
    assert [j.status for j in store.list(OWNER)][0] is JobStatus.QUEUED  # the second was not claimed


def test_a_worker_that_lost_its_lease_writes_nothing(store: JobStore, tmp_path: Path) -> None:
    started, go_on = threading.Event(), threading.Event()

    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        started.set()
        go_on.wait(10)
        return {"stale": True}

    worker = Worker(store, _settings(tmp_path), run_job=job)
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run_once)
    thread.start()
    assert started.wait(10)
    # Meanwhile the job was reclaimed and handed to another attempt (new token).
    with store.db.write() as conn:
        conn.execute(update(jobs).where(jobs.c.id == jid).values(lease_token="someone-else"))
    go_on.set()
    thread.join(timeout=10)
    job_now = store.get(OWNER, jid)
    assert (job_now.status, job_now.result) == (JobStatus.RUNNING, None)


@pytest.mark.parametrize("grace", [0.0])
def test_run_loop_drains_the_queue_and_beats(store: JobStore, tmp_path: Path, grace: float) -> None:
    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        return {"seed": payload.seed}

    ids = [store.enqueue(owner=OWNER, payload=make_payload(i))[0].id for i in range(5)]
    worker = Worker(store, _settings(tmp_path, grace_seconds=grace), run_job=job)
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    try:
        _wait_for(lambda: all(_status(store, i) is JobStatus.SUCCEEDED for i in ids))
        _wait_for(lambda: store.live_workers(within_seconds=60) == 1)
    finally:
        worker.request_stop()
        thread.join(timeout=10)
    assert [store.get(OWNER, i).result["seed"] for i in ids] == list(range(5))
