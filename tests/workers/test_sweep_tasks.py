"""A sweep's child tasks in the job store, on SQLite and PostgreSQL: the evaluation waits while
they run, is queued again (to be assembled) when all have succeeded, fails when one fails,
is cancelled with them, shows their summed progress, and hides them from the API's reads."""

from __future__ import annotations

from sqlalchemy import update

from harvest_store.tables import jobs
from tests.workers.job_helpers import make_payload
from workers.jobs import Claim, JobStatus
from workers.store import JobStore

OWNER = "key_a"


def _split(store: JobStore, n: int = 3) -> tuple[str, list[str]]:
    """A claimed evaluation split into n tasks: (its id, the tasks' ids)."""
    parent, _ = store.enqueue(owner=OWNER, payload=make_payload(0))
    claim = store.claim("splitter", 30)
    assert claim is not None and claim.job.id == parent.id
    assert store.sweeps.fan_out(parent.id, claim.lease_token, [make_payload(i + 1) for i in range(n)])
    return parent.id, [t.id for t in store.sweeps.tasks_of(parent.id)]


def _claim(store: JobStore, worker: str = "w") -> Claim:
    claim = store.claim(worker, 30)
    assert claim is not None
    return claim


def test_the_sweep_waits_for_its_tasks_then_is_queued_to_be_assembled(store: JobStore) -> None:
    parent_id, task_ids = _split(store)
    waiting = store.get(OWNER, parent_id)
    assert (waiting.status, waiting.tasks, waiting.attempts, waiting.worker_id) == (JobStatus.RUNNING, 3, 0, None)
    assert [t.payload for t in store.sweeps.tasks_of(parent_id)] == [make_payload(i + 1) for i in range(3)]  # in order
    for n, task_id in enumerate(task_ids):
        claim = _claim(store)
        assert (claim.job.id, claim.job.parent_id) == (task_id, parent_id)  # a task, never the waiting sweep
        assert store.set_progress(task_id, claim.lease_token, 0.5)
        assert store.get(OWNER, parent_id).progress == (n + 0.5) / 3  # the mean of its tasks'
        assert store.get(OWNER, parent_id).status is JobStatus.RUNNING
        assert store.finish(task_id, claim.lease_token, JobStatus.SUCCEEDED, result={"part": n})
    assert store.get(OWNER, parent_id).status is JobStatus.QUEUED
    assembly = _claim(store, "assembler")
    assert (assembly.job.id, assembly.job.tasks, assembly.job.attempts, assembly.job.progress) == (parent_id, 3, 1, 1.0)
    assert [t.result for t in store.sweeps.tasks_of(parent_id)] == [{"part": 0}, {"part": 1}, {"part": 2}]
    assert store.finish(parent_id, assembly.lease_token, JobStatus.SUCCEEDED, result={"whole": True})
    assert store.get(OWNER, parent_id).result == {"whole": True}


def test_tasks_are_not_evaluations_to_the_api(store: JobStore) -> None:
    parent_id, task_ids = _split(store)
    assert [j.id for j in store.list(OWNER)] == [parent_id]
    assert store.get(OWNER, task_ids[0]) is None
    assert store.request_cancel(OWNER, task_ids[0]) is None
    assert store.metrics.counts_by_status()["queued"] == 0 and store.metrics.counts_by_status()["running"] == 1


def test_a_failed_task_fails_the_sweep_and_stops_the_others(store: JobStore) -> None:
    parent_id, task_ids = _split(store)
    first, second = _claim(store), _claim(store)
    assert store.finish(first.job.id, first.lease_token, JobStatus.FAILED, error="budget exceeded")
    failed = store.get(OWNER, parent_id)
    assert failed.status is JobStatus.FAILED and failed.error == "a task of this sweep failed: budget exceeded"
    tasks = {t.id: t for t in store.sweeps.tasks_of(parent_id)}
    assert tasks[task_ids[2]].status is JobStatus.CANCELLED  # was queued
    assert store.heartbeat(second.job.id, second.lease_token, 30).cancel_requested  # through its sweep's failure
    store.finish(second.job.id, second.lease_token, JobStatus.CANCELLED, error="cancelled on request")
    assert store.get(OWNER, parent_id).status is JobStatus.FAILED  # settled once


def test_cancelling_the_sweep_cancels_its_tasks(store: JobStore) -> None:
    parent_id, task_ids = _split(store)
    running = _claim(store)
    asked = store.request_cancel(OWNER, parent_id)
    assert asked is not None and asked.status is JobStatus.RUNNING and asked.cancel_requested  # a task still runs
    statuses = [t.status for t in store.sweeps.tasks_of(parent_id)]
    assert statuses == [JobStatus.RUNNING, JobStatus.CANCELLED, JobStatus.CANCELLED]
    assert store.heartbeat(running.job.id, running.lease_token, 30).cancel_requested  # its worker stops it
    store.finish(running.job.id, running.lease_token, JobStatus.CANCELLED, error="cancelled on request")
    assert store.get(OWNER, parent_id).status is JobStatus.CANCELLED
    assert store.claim("w", 30) is None


def test_a_crashed_task_is_recovered_and_the_sweep_completes(store: JobStore) -> None:
    parent_id, task_ids = _split(store, 2)
    dead = _claim(store, "dead-worker")  # its supervisor saw it exit
    assert store.release_dead_worker("dead-worker", "its process exited with -9") == 1
    hung = _claim(store, "hung-worker")
    assert hung.job.id == task_ids[0] and hung.job.attempts == 2  # the released task, again
    with store.db.write() as conn:  # its lease lapses
        conn.execute(update(jobs).where(jobs.c.id == hung.job.id).values(lease_expires_at=0.0))
    assert store.reclaim_expired() == 1
    assert not store.finish(dead.job.id, dead.lease_token, JobStatus.SUCCEEDED, result={"stale": 1})  # fenced out
    assert store.get(OWNER, parent_id).status is JobStatus.RUNNING
    for _ in task_ids:
        claim = _claim(store)
        store.finish(claim.job.id, claim.lease_token, JobStatus.SUCCEEDED, result={"id": claim.job.id})
    assert store.get(OWNER, parent_id).status is JobStatus.QUEUED  # ready to be assembled
    assert [t.result for t in store.sweeps.tasks_of(parent_id)] == [{"id": i} for i in task_ids]


def test_a_task_that_runs_out_of_attempts_fails_the_sweep(store: JobStore) -> None:
    parent_id, _ = _split(store, 1)
    for attempt in range(3):
        claim = _claim(store)
        status = store.retry_or_fail(claim.job.id, claim.lease_token, f"crash {attempt}")
        assert status is (JobStatus.QUEUED if attempt < 2 else JobStatus.FAILED)
    assert store.get(OWNER, parent_id).error == "a task of this sweep failed: crash 2"


def test_fan_out_is_fenced(store: JobStore) -> None:
    parent, _ = store.enqueue(owner=OWNER, payload=make_payload())
    claim = _claim(store)
    assert store.release(parent.id, claim.lease_token)
    assert not store.sweeps.fan_out(parent.id, claim.lease_token, [make_payload(1)])
    assert store.sweeps.tasks_of(parent.id) == []
