"""The worker loop in-process, with injected jobs: outcomes, retries, cancel, shutdown, and a
lost lease. The periods under test (heartbeat, grace, time limit, the wait for a job asked to
stop) run on a ManualClock the test moves, so none of them is raced by a real wait."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import update

from harvest_core.errors import EvaluationCancelled, EvaluationError
from harvest_store.blobs import DatabaseBlobs
from harvest_store.tables import jobs
from tests.workers.fake_jobs import report_like
from tests.workers.job_helpers import make_payload
from workers.clock import ManualClock
from workers.config import WorkerSettings
from workers.jobs import JobPayload, JobStatus
from workers.store import JobStore
from workers.worker import Worker

OWNER = "key_a"


def _settings(tmp_path: Path, **changes: Any) -> WorkerSettings:
    return WorkerSettings(
        data_dir=tmp_path, lease_seconds=changes.pop("lease_seconds", 3), poll_seconds=0.05, **changes
    )


def _wait_for(predicate: Callable[[], bool], timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.05)


def _advance_until(clock: ManualClock, predicate: Callable[[], bool], step: float) -> None:
    """Move the worker's clock forward by `step` at a time until `predicate` holds. How far it
    moves before then depends on how soon the worker's threads run, which the test does not
    assert; the real-time bound only stops a test that would otherwise hang."""
    deadline = time.monotonic() + 30
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met with the clock at {clock.monotonic():g} s")
        clock.advance(step)
        time.sleep(0.02)


def _status(store: JobStore, job_id: str) -> JobStatus:
    return store.get(OWNER, job_id).status


def test_success_writes_result_and_progress(store: JobStore, tmp_path: Path) -> None:
    seen: list[float] = []

    def job(
        payload: JobPayload, *, blobs: Any, progress: Callable[[float], None], should_cancel: Callable[[], bool]
    ) -> dict[str, Any]:
        assert isinstance(blobs, DatabaseBlobs) and blobs.db is store.db  # the default store
        progress(0.5)
        seen.append(store.get(OWNER, jid).progress)
        return report_like("test", episodes=payload.episodes)

    jid = store.enqueue(owner=OWNER, payload=make_payload(3))[0].id
    assert Worker(store, _settings(tmp_path), run_job=job).run_once()
    done = store.get(OWNER, jid)
    assert (done.status, done.result["episodes"], done.progress, seen) == (JobStatus.SUCCEEDED, 4, 1.0, [0.5])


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
        return report_like("test")

    return job


def test_cancel_stops_a_running_job(store: JobStore, tmp_path: Path) -> None:
    started, clock = threading.Event(), ManualClock()
    worker = Worker(store, _settings(tmp_path, lease_seconds=1.5), run_job=_cancellable(started), clock=clock)
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run_once)
    thread.start()
    assert started.wait(10)
    store.request_cancel(OWNER, jid)
    # The request reaches the job through the heartbeat (every 0.5 s of the worker's clock).
    _advance_until(clock, lambda: not thread.is_alive(), step=0.5)
    # Cancelled, not succeeded: the request was seen while the job ran (left alone it runs 20 s
    # and returns a result).
    assert _status(store, jid) is JobStatus.CANCELLED


def test_stop_releases_the_job_after_the_grace_period(store: JobStore, tmp_path: Path) -> None:
    started, clock = threading.Event(), ManualClock()
    worker = Worker(store, _settings(tmp_path, grace_seconds=0.3), run_job=_cancellable(started), clock=clock)
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    assert started.wait(10)
    worker.request_stop()  # what SIGTERM does
    clock.advance(0.3)  # the grace period is over: the job is asked to stop
    thread.join(timeout=10)
    assert not thread.is_alive()
    released = store.get(OWNER, jid)
    assert (released.status, released.attempts) == (JobStatus.QUEUED, 0)
    assert store.registry.live(within_seconds=60) == 0  # it removed its row on the way out


def test_stop_lets_a_short_job_finish(store: JobStore, tmp_path: Path) -> None:
    started, stop_asked = threading.Event(), threading.Event()

    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        started.set()
        stop_asked.wait(10)  # ends within its grace period, which the unmoved clock never ends
        return report_like("test")

    worker = Worker(store, _settings(tmp_path, grace_seconds=10), run_job=job, clock=ManualClock())
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    store.enqueue(owner=OWNER, payload=make_payload(1))
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    assert started.wait(10)
    worker.request_stop()
    stop_asked.set()
    thread.join(timeout=10)
    assert _status(store, jid) is JobStatus.SUCCEEDED
    assert [j.status for j in store.list(OWNER)][0] is JobStatus.QUEUED  # the second was not claimed


def test_a_worker_that_lost_its_lease_writes_nothing(store: JobStore, tmp_path: Path) -> None:
    started, go_on = threading.Event(), threading.Event()

    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        started.set()
        go_on.wait(10)
        return report_like("test")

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
        return report_like("test", seed=payload.seed)

    ids = [store.enqueue(owner=OWNER, payload=make_payload(i))[0].id for i in range(5)]
    worker = Worker(store, _settings(tmp_path, grace_seconds=grace), run_job=job)
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    try:
        _wait_for(lambda: all(_status(store, i) is JobStatus.SUCCEEDED for i in ids))
        _wait_for(lambda: store.registry.live(within_seconds=60) == 1)
    finally:
        worker.request_stop()
        thread.join(timeout=10)
    assert [store.get(OWNER, i).result["seed"] for i in ids] == list(range(5))


def test_a_job_over_its_time_limit_fails(store: JobStore, tmp_path: Path) -> None:
    clock = ManualClock()

    def job(payload: JobPayload, *, should_cancel: Callable[[], bool], **_: Any) -> dict[str, Any]:
        for _ in range(200):  # 20 s of the worker's clock, 0.1 s a step
            if should_cancel():
                raise EvaluationCancelled("stopped")
            clock.advance(0.1)
        return report_like("test")

    worker = Worker(store, _settings(tmp_path, job_timeout_seconds=0.3), run_job=job, clock=clock)
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    assert worker.run_once()
    failed = store.get(OWNER, jid)
    assert clock.monotonic() < 1.0  # stopped at its limit, not at the end of its 20 s
    # Failed for its time limit, not succeeded.
    assert (failed.status, failed.error, failed.attempts) == (
        JobStatus.FAILED,
        "ran over the 0.3 s time limit (HARVEST_JOB_TIMEOUT_SECONDS)",
        1,
    )


def test_a_second_stop_skips_the_grace_period(store: JobStore, tmp_path: Path) -> None:
    started = threading.Event()
    # The clock never moves: the grace period cannot end by itself, only by the second stop.
    worker = Worker(store, _settings(tmp_path, grace_seconds=60), run_job=_cancellable(started), clock=ManualClock())
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    assert started.wait(10)
    worker.request_stop()
    thread.join(timeout=0.3)  # a chance to stop too early, were the first stop to end the job
    assert thread.is_alive() and _status(store, jid) is JobStatus.RUNNING  # in its grace period
    worker.request_stop()  # a second Ctrl-C
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert (store.get(OWNER, jid).status, store.get(OWNER, jid).attempts) == (JobStatus.QUEUED, 0)


@pytest.mark.parametrize(
    ("changes", "status", "error"),
    [
        ({"grace_seconds": 0.0}, JobStatus.QUEUED, None),  # shutting down: released
        ({"job_timeout_seconds": 0.2}, JobStatus.FAILED, "ran over the 0.2 s time limit (HARVEST_JOB_TIMEOUT_SECONDS)"),
        ({}, JobStatus.CANCELLED, "cancelled on request"),
    ],
)
def test_a_job_that_ignores_should_cancel_gets_its_outcome_anyway(
    store: JobStore, tmp_path: Path, changes: dict[str, Any], status: JobStatus, error: str | None
) -> None:
    """A phase that never polls should_cancel: the heartbeat thread writes the outcome the job
    would have had (a shut-down worker's job is back in the queue before the supervisor kills
    the worker), and nothing the job returns afterwards is written."""
    started, go_on = threading.Event(), threading.Event()

    def stubborn(payload: JobPayload, **_: Any) -> dict[str, Any]:
        started.set()
        go_on.wait(30)
        return report_like("test")

    clock = ManualClock()
    worker = Worker(store, _settings(tmp_path, lease_seconds=1.5, **changes), run_job=stubborn, clock=clock)
    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    thread = threading.Thread(target=worker.run, kwargs={"install_signals": False})
    thread.start()
    try:
        assert started.wait(10)
        if "grace_seconds" in changes:
            worker.request_stop()
        elif not changes:
            store.request_cancel(OWNER, jid)
        # Written by the heartbeat thread (STOP_WAIT_S, 2 s of the worker's clock, after the
        # heartbeat that saw the reason) while the job itself is still at it: the outcome does not
        # wait for the job.
        _advance_until(clock, lambda: _status(store, jid) is status, step=0.5)
        assert thread.is_alive()
    finally:
        go_on.set()
        worker.request_stop()
        thread.join(timeout=10)
    job = store.get(OWNER, jid)
    assert (job.status, job.error, job.result) == (status, error, None)
    assert job.attempts == (0 if status is JobStatus.QUEUED else 1)


def test_a_job_that_stops_unasked_fails(store: JobStore, tmp_path: Path) -> None:
    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        raise EvaluationCancelled("gave up")

    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    Worker(store, _settings(tmp_path), run_job=job).run_once()
    failed = store.get(OWNER, jid)
    assert (failed.status, failed.error, failed.attempts) == (
        JobStatus.FAILED,
        "gave up",
        1,
    )  # not released to loop forever


def test_the_runner_reads_a_stored_bundle_whatever_the_upload_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hashlib

    import harvest_core.policies.bundle
    from harvest_core.policies.bundle import bundle_bytes
    from harvest_core.policies.network import init_bundle
    from harvest_core.sim.scenario import PRESETS
    from harvest_store.blobs import FileBlobs
    from workers.runner import run_evaluation

    data = bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=0))
    sha = hashlib.sha256(data).hexdigest()
    FileBlobs(tmp_path).put(sha, data)
    limits: list[int] = []
    real = harvest_core.policies.bundle.read_bundle

    def spy(blob: bytes, *, max_bytes: int) -> Any:
        limits.append(max_bytes)
        return real(blob, max_bytes=max_bytes)

    monkeypatch.setattr(harvest_core.policies.bundle, "read_bundle", spy)
    payload = make_payload(scenario=PRESETS["paper-4-targets"].model_dump(mode="json"), policy_sha256=sha, episodes=1)
    report = run_evaluation(payload, blobs=FileBlobs(tmp_path), progress=lambda f: None, should_cancel=lambda: False)
    assert report["policy_sha256"] == sha and limits == [len(data)]


@pytest.mark.parametrize(
    "result",
    [
        {"episodes": 4},  # not a report at all
        report_like("test") | {"seed": "zero"},  # a report with a field of the wrong type
        {**report_like("test"), "conditions": [{**report_like("test")["conditions"][0], "degradation": float("inf")}]},
    ],
    ids=["not_a_report", "wrong_type", "infinite_number"],
)
def test_a_result_that_is_not_a_report_fails_the_job_and_is_never_stored(
    store: JobStore, tmp_path: Path, result: dict[str, Any]
) -> None:
    """Issue 28, D4: never a `succeeded` job whose result breaks the schema."""

    def job(payload: JobPayload, **_: Any) -> dict[str, Any]:
        return result

    jid = store.enqueue(owner=OWNER, payload=make_payload())[0].id
    assert Worker(store, _settings(tmp_path), run_job=job).run_once()
    failed = store.get(OWNER, jid)
    assert (failed.status, failed.result, failed.attempts) == (JobStatus.FAILED, None, 1)
    assert "not a SPEC §7 report" in (failed.error or "")
