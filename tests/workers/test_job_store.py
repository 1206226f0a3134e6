"""The job store's state machine and fencing, on SQLite and PostgreSQL."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from sqlalchemy import select, update

from harvest_store.tables import jobs
from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus
from workers.store import JobStore

OWNER, OTHER = "key_a", "key_b"


def _expire(store: JobStore, job_id: str) -> None:
    """Make a running job's lease lapse now (as if its worker had died a while ago)."""
    with store.db.write() as conn:
        conn.execute(update(jobs).where(jobs.c.id == job_id).values(lease_expires_at=0.0))


def test_claim_run_finish(store: JobStore) -> None:
    job, created = store.enqueue(owner=OWNER, payload=make_payload(1))
    assert created and job.status is JobStatus.QUEUED and job.attempts == 0
    claim = store.claim("w1", lease_seconds=30)
    assert claim is not None and claim.job.id == job.id
    assert claim.job.status is JobStatus.RUNNING and claim.job.attempts == 1 and claim.job.worker_id == "w1"
    assert store.claim("w2", lease_seconds=30) is None  # nothing else queued
    assert store.set_progress(job.id, claim.lease_token, 0.5)
    assert store.get(OWNER, job.id).progress == 0.5
    assert store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result={"x": [1, 2.5]})
    done = store.get(OWNER, job.id)
    assert done.status is JobStatus.SUCCEEDED and done.result == {"x": [1, 2.5]} and done.progress == 1.0
    assert done.finished_at is not None and done.started_at is not None and done.finished_at >= done.started_at
    assert done.payload == make_payload(1)


def test_claims_oldest_first(store: JobStore) -> None:
    ids = [store.enqueue(owner=OWNER, payload=make_payload(i))[0].id for i in range(3)]
    claimed = [store.claim("w", 30).job.id for _ in range(3)]
    assert claimed == ids


def test_progress_is_clamped(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    claim = store.claim("w", 30)
    store.set_progress(job.id, claim.lease_token, 7.0)
    assert store.get(OWNER, job.id).progress == 1.0
    store.set_progress(job.id, claim.lease_token, -1.0)
    assert store.get(OWNER, job.id).progress == 0.0


def test_stale_attempt_is_fenced_out(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    first = store.claim("w1", 30)
    _expire(store, job.id)
    assert store.reclaim_expired() == 1
    assert store.get(OWNER, job.id).status is JobStatus.QUEUED
    second = store.claim("w2", 30)
    assert second.job.attempts == 2 and second.lease_token != first.lease_token
    # The first worker wakes up: none of its writes may land.
    assert not store.heartbeat(job.id, first.lease_token, 30).held
    assert not store.set_progress(job.id, first.lease_token, 0.9)
    assert not store.finish(job.id, first.lease_token, JobStatus.SUCCEEDED, result={"stale": True})
    assert store.retry_or_fail(job.id, first.lease_token, "boom") is None
    assert not store.release(job.id, first.lease_token)
    assert store.finish(job.id, second.lease_token, JobStatus.SUCCEEDED, result={"fresh": True})
    assert store.get(OWNER, job.id).result == {"fresh": True}
    assert not store.finish(job.id, second.lease_token, JobStatus.FAILED, error="twice")  # once only


def _lease_end(store: JobStore, job_id: str) -> float:
    with store.db.read() as conn:
        return conn.execute(select(jobs.c.lease_expires_at).where(jobs.c.id == job_id)).scalar_one()


def _lapse(store: JobStore, job_id: str) -> None:
    """The lease's end moved an hour into the past: the job's worker fell silent that long ago,
    without the test waiting for it."""
    with store.db.write() as conn:
        conn.execute(update(jobs).where(jobs.c.id == job_id).values(lease_expires_at=jobs.c.lease_expires_at - 3600))


def test_heartbeat_extends_the_lease(store: JobStore) -> None:
    """Each heartbeat pushes the lease's end forward; only a lapsed lease is reclaimed. The
    leases are long where the test needs them not to lapse, so a stalled test cannot fail it."""
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    claim = store.claim("w", lease_seconds=60)
    ends = [_lease_end(store, job.id)]
    for _ in range(2):
        time.sleep(0.05)
        assert store.heartbeat(job.id, claim.lease_token, 60).held
        ends.append(_lease_end(store, job.id))
        assert store.reclaim_expired() == 0
    assert ends == sorted(ends) and len(set(ends)) == 3
    assert store.heartbeat(job.id, claim.lease_token, 60).held  # a last renewal, then silence
    _lapse(store, job.id)
    assert store.reclaim_expired() == 1


def test_expired_lease_fails_after_max_attempts(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload(), max_attempts=2)
    for attempt in (1, 2):
        claim = store.claim("w", 30)
        assert claim.job.attempts == attempt
        _expire(store, job.id)
        store.reclaim_expired()
    failed = store.get(OWNER, job.id)
    assert failed.status is JobStatus.FAILED
    assert failed.error == "attempt 2 lost its worker (lease expired)"
    assert failed.finished_at is not None
    assert store.claim("w", 30) is None


def test_retry_then_fail_with_last_error(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload(), max_attempts=2)
    claim = store.claim("w", 30)
    assert store.retry_or_fail(job.id, claim.lease_token, "first error") is JobStatus.QUEUED
    claim = store.claim("w", 30)
    assert store.retry_or_fail(job.id, claim.lease_token, "second error") is JobStatus.FAILED
    final = store.get(OWNER, job.id)
    assert (final.status, final.error, final.attempts) == (JobStatus.FAILED, "second error", 2)


def test_release_does_not_count_as_an_attempt(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    claim = store.claim("w", 30)
    assert store.release(job.id, claim.lease_token)
    released = store.get(OWNER, job.id)
    assert (released.status, released.attempts, released.worker_id) == (JobStatus.QUEUED, 0, None)
    assert store.claim("w", 30).job.attempts == 1


def test_cancel_queued_running_and_finished(store: JobStore) -> None:
    queued, _ = store.enqueue(owner=OWNER, payload=make_payload(1))
    running, _ = store.enqueue(owner=OWNER, payload=make_payload(2))
    done, _ = store.enqueue(owner=OWNER, payload=make_payload(3))
    assert store.request_cancel(OWNER, queued.id).status is JobStatus.CANCELLED
    # claim() takes the oldest queued job: that is `running` now that `queued` is cancelled.
    claim = store.claim("w", 30)
    assert claim.job.id == running.id
    flagged = store.request_cancel(OWNER, running.id)
    assert flagged.status is JobStatus.RUNNING and flagged.cancel_requested
    assert store.heartbeat(running.id, claim.lease_token, 30).cancel_requested
    assert store.finish(running.id, claim.lease_token, JobStatus.CANCELLED)
    c3 = store.claim("w", 30)
    store.finish(done.id, c3.lease_token, JobStatus.SUCCEEDED, result={})
    assert store.request_cancel(OWNER, done.id).status is JobStatus.SUCCEEDED  # unchanged
    assert store.request_cancel(OTHER, queued.id) is None  # not theirs


def test_reclaim_honours_a_cancel_request(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    store.claim("w", 30)
    store.request_cancel(OWNER, job.id)
    _expire(store, job.id)
    store.reclaim_expired()
    assert store.get(OWNER, job.id).status is JobStatus.CANCELLED


def test_idempotency_key_is_per_owner(store: JobStore) -> None:
    a, created_a = store.enqueue(owner=OWNER, payload=make_payload(1), idempotency_key="k", request_sha256="h1")
    again, created_again = store.enqueue(owner=OWNER, payload=make_payload(2), idempotency_key="k", request_sha256="h2")
    other, created_other = store.enqueue(owner=OTHER, payload=make_payload(1), idempotency_key="k", request_sha256="h1")
    assert created_a and not created_again and created_other
    assert again.id == a.id and again.request_sha256 == "h1"  # the caller detects the mismatch
    assert other.id != a.id


def test_owner_isolation_filters_and_pages(store: JobStore) -> None:
    mine = [store.enqueue(owner=OWNER, payload=make_payload(i, policy_id=f"po_{i % 2:024d}"))[0].id for i in range(5)]
    store.enqueue(owner=OTHER, payload=make_payload(9))
    assert store.get(OTHER, mine[0]) is None
    assert [j.id for j in store.list(OWNER)] == mine[::-1]
    assert [j.id for j in store.list(OWNER, policy_id="po_" + "0" * 24)] == [mine[4], mine[2], mine[0]]
    page1 = store.list(OWNER, limit=2)
    page2 = store.list(OWNER, limit=2, before=page1[-1].id)
    assert [j.id for j in page1 + page2] == mine[::-1][:4]
    store.request_cancel(OWNER, mine[1])
    assert [j.id for j in store.list(OWNER, status=JobStatus.CANCELLED)] == [mine[1]]


def test_lists_can_leave_the_results_out(store: JobStore) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    claim = store.claim("w", 30)
    store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result={"big": [1.0] * 100})
    assert store.list(OWNER)[0].result == {"big": [1.0] * 100}
    light = store.list(OWNER, with_result=False)[0]
    assert (light.id, light.status, light.result, light.payload) == (job.id, JobStatus.SUCCEEDED, None, job.payload)


def test_redact_url() -> None:
    from harvest_store.db import redact_url

    assert (
        redact_url("postgresql+psycopg://harvest:s3cret@db.example/harvest")
        == "postgresql+psycopg://harvest:***@db.example/harvest"
    )
    assert redact_url("sqlite:///./harvest.db") == "sqlite:///./harvest.db"
    assert "s3cret" not in redact_url("::not a url with s3cret::")


def test_worker_registry_and_metrics(store: JobStore) -> None:
    store.registry.beat("w1", hostname="h", pid=1, current_job=None)
    store.registry.beat("w1", hostname="h", pid=1, current_job="ev_x")
    store.registry.beat("w2", hostname="h", pid=2, current_job=None)
    assert store.registry.live(within_seconds=30) == 2
    store.registry.gone("w2")
    assert store.registry.live(within_seconds=30) == 1
    job, _ = store.enqueue(owner=OWNER, payload=make_payload())
    store.enqueue(owner=OWNER, payload=make_payload(1))
    claim = store.claim("w1", 30)
    time.sleep(0.05)
    store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result={})
    counts = store.metrics.counts_by_status()
    assert counts == {"queued": 1, "running": 0, "succeeded": 1, "failed": 0, "cancelled": 0}
    hist = store.metrics.duration_histogram((0.01, 100.0))
    buckets, total, count = hist["succeeded"]
    assert count == 1 and buckets == [0, 1] and 0.04 < total < 100


def test_workers_package_does_not_import_the_service() -> None:
    code = (
        "import sys, workers.worker, workers.store, workers.supervisor, workers.runner;"
        "bad = [m for m in sys.modules if m == 'service' or m.startswith('service.')];"
        "sys.exit(f'workers imported {bad}' if bad else 0)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("url", ["mysql://x/y", "not a url", "postgresql+psycopg2://u@h/db"])
def test_unsupported_database_urls_are_refused(url: str) -> None:
    from harvest_store.db import DatabaseConfigError, make_engine

    with pytest.raises(DatabaseConfigError):
        make_engine(url)


def test_ids_sort_in_the_order_they_were_made(monkeypatch) -> None:
    """Issue 12, defect 10: ids made within one millisecond (or one clock tick) used to carry
    a random tail only, so they did not sort by creation and claims were not FIFO."""
    from harvest_store import ids as jobs_module

    monkeypatch.setattr(jobs_module.time, "time_ns", lambda: 1_700_000_000_000_000_000)  # a stopped clock
    made = [jobs_module.sortable_id("ev_") for _ in range(200)]
    assert made == sorted(made) and len(set(made)) == 200
    assert all(len(i) == len("ev_") + 24 for i in made)
    old_format = "ev_" + f"{1_700_000_000_000:012x}" + "f" * 12  # 12 hex digits of milliseconds
    assert old_format < min(made)


def test_claims_are_first_in_first_out(store: JobStore) -> None:
    ids = [store.enqueue(owner=OWNER, payload=make_payload(i))[0].id for i in range(30)]
    assert [store.claim("w", 30).job.id for _ in ids] == ids
