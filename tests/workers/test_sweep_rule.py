"""When a worker splits an evaluation into child tasks (workers.sweep.parts_of), on SQLite and
PostgreSQL, through Worker.run_once: by default only a sweep whose estimate is at least
HARVEST_FANOUT_MIN_TASK_SECONDS (2 s) a task, while more than one worker is live; the
HARVEST_FANOUT_MIN_CONDITIONS override decides alone when set. The reports of split sweeps are
compared with the single-worker ones in test_sweep_fanout.py."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import update

from harvest_store.tables import worker_heartbeats
from tests.workers.fake_jobs import report_like
from tests.workers.job_helpers import make_payload
from workers.config import WorkerSettings
from workers.jobs import Job, JobStatus
from workers.store import JobStore
from workers.worker import Worker

OWNER = "key_a"
# Nominal + uniform at 3 epsilons: 3 tasks, so the default rule splits it from 3 x 2 = 6 s.
SWEEP = {"attacks": ["uniform"], "epsilons": [0.1, 0.2, 0.3]}
THRESHOLD = 6.0


def _whole(payload: Any, **_: Any) -> dict[str, Any]:
    return report_like("whole")


def _after_one_claim(store: JobStore, tmp_path: Path, estimate: float | None, live: int, **settings: Any) -> Job:
    """The evaluation after one worker (w0, with `live` - 1 others live) claimed it."""
    job, _ = store.enqueue(owner=OWNER, payload=make_payload(0, **SWEEP), estimated_seconds=estimate)
    for i in range(live):
        store.registry.beat(f"w{i}", hostname="h", pid=i, current_job=None)
    worker = Worker(
        store, WorkerSettings(data_dir=tmp_path, lease_seconds=30, **settings), run_job=_whole, worker_id="w0"
    )
    assert worker.run_once()
    after = store.get(OWNER, job.id)
    assert after is not None
    return after


def _split(job: Job, store: JobStore) -> bool:
    tasks = store.sweeps.tasks_of(job.id)
    if job.tasks is None:
        assert (job.status, job.result["version"], tasks) == (JobStatus.SUCCEEDED, "whole", [])
        return False
    assert job.status is JobStatus.RUNNING and job.tasks == len(tasks) == 3
    return True


@pytest.mark.parametrize(
    ("estimate", "live", "settings", "split"),
    [
        pytest.param(THRESHOLD * 0.99, 2, {}, False, id="cheap sweep, 2 workers: whole"),
        pytest.param(THRESHOLD, 2, {}, True, id="at the threshold, 2 workers: split"),
        pytest.param(1000.0, 1, {}, False, id="expensive, 1 worker: whole"),
        pytest.param(1000.0, 3, {}, True, id="expensive, 3 workers: split"),
        pytest.param(None, 2, {}, False, id="no estimate: whole"),
        pytest.param(1000.0, 2, {"fanout_min_task_seconds": math.inf}, False, id="inf: never automatically"),
        pytest.param(0.0, 2, {"fanout_min_task_seconds": 0.0}, True, id="0 s a task: any sweep with 2 workers"),
        pytest.param(None, 1, {"fanout_min_conditions": 2}, True, id="override: split on 1 worker, no estimate"),
        pytest.param(0.0, 1, {"fanout_min_conditions": 4}, True, id="override at 4 of 4 conditions: split"),
        pytest.param(
            1000.0,
            2,
            {"fanout_min_conditions": 5},
            False,
            id="override over 4 conditions: whole, whatever the estimate",
        ),
    ],
)
def test_when_a_sweep_is_split(
    store: JobStore, tmp_path: Path, estimate: float | None, live: int, settings: dict[str, Any], split: bool
) -> None:
    assert _split(_after_one_claim(store, tmp_path, estimate, live, **settings), store) is split


def test_a_worker_whose_heartbeat_is_stale_is_not_counted(store: JobStore, tmp_path: Path) -> None:
    store.registry.beat("gone", hostname="h", pid=9, current_job=None)
    with store.db.write() as conn:  # its last beat, two leases ago
        conn.execute(
            update(worker_heartbeats)
            .where(worker_heartbeats.c.id == "gone")
            .values(heartbeat_at=worker_heartbeats.c.heartbeat_at - 60)
        )
    assert not _split(_after_one_claim(store, tmp_path, 1000.0, 1), store)


def test_the_default_is_the_automatic_rule() -> None:
    defaults = WorkerSettings()
    assert (defaults.fanout_min_task_seconds, defaults.fanout_min_conditions) == (2.0, 0)
