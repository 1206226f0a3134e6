"""Which job stored which per-episode entry (harvest_store.tables.episode_blobs, for the owner's
storage quota), on SQLite and PostgreSQL: one row per job and condition with the entry's stored
size; a retried attempt adds no entry and no row, an identical later job adds no entry, and a
sweep's tasks share the nominal condition's entry."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from harvest_core.sim.scenario import PRESETS, scenario_sha256
from harvest_store.blobs import DatabaseBlobs
from harvest_store.tables import episode_blobs, policy_blobs
from tests.workers.job_helpers import make_payload
from workers.config import WorkerSettings
from workers.episodes import episodes_key, record_episodes
from workers.jobs import JobPayload, JobStatus
from workers.runner import run_evaluation
from workers.store import JobStore
from workers.worker import Worker

OWNER = "key_a"


@pytest.fixture
def payload(store: JobStore, moving_bundle_bytes: bytes) -> JobPayload:
    sha = hashlib.sha256(moving_bundle_bytes).hexdigest()
    DatabaseBlobs(store.db).put(sha, moving_bundle_bytes)
    scenario = PRESETS["paper-4-targets"]
    return make_payload(
        scenario=scenario.model_dump(mode="json"),
        scenario_sha256=scenario_sha256(scenario),
        policy_sha256=sha,
        attacks=["uniform"],
        epsilons=[0.05, 0.1],
        episodes=3,
        seed=5,
    )


def _run(store: JobStore, payload: JobPayload, tmp_path: Path, *, fanout: int = 0, run_job: Any = None) -> str:
    job, _ = store.enqueue(owner=OWNER, payload=payload)
    settings = WorkerSettings(data_dir=tmp_path, lease_seconds=30, poll_seconds=0.05, fanout_min_conditions=fanout)
    worker = Worker(store, settings, worker_id="w", **({"run_job": run_job} if run_job else {}))
    while store.get(OWNER, job.id).status is not JobStatus.SUCCEEDED:
        assert worker.run_once(), store.get(OWNER, job.id).error
    return job.id


def _rows(store: JobStore) -> list[tuple[str, str, int]]:
    with store.db.read() as conn:
        query = select(episode_blobs.c.job_id, episode_blobs.c.sha256, episode_blobs.c.size_bytes)
        return sorted(tuple(r) for r in conn.execute(query.where(episode_blobs.c.owner == OWNER)))


def _blob_count(store: JobStore) -> int:
    with store.db.read() as conn:
        return int(conn.scalar(select(func.count()).select_from(policy_blobs)))


def test_each_condition_recorded_once_and_a_rerun_adds_no_entry(
    store: JobStore, payload: JobPayload, tmp_path: Path
) -> None:
    first = _run(store, payload, tmp_path)
    report = store.get(OWNER, first).result
    keys = sorted(episodes_key(report, c) for c in report["conditions"])
    blobs = DatabaseBlobs(store.db)
    assert _rows(store) == [(first, k, len(blobs.get(k))) for k in keys]
    entries = _blob_count(store)  # the policy and the three conditions
    assert entries == 4
    # Recording the same job again (a worker that took over, a retried write) adds nothing.
    assert record_episodes(store.db, blobs, job_id=first, owner=OWNER, report=report) == 0
    again = _run(store, payload, tmp_path)  # an identical later job: the same entries
    assert _blob_count(store) == entries
    rows = _rows(store)
    assert len(rows) == 6 and {r[1] for r in rows} == set(keys) and {r[0] for r in rows} == {first, again}


def test_a_retried_attempt_stores_no_second_copy(store: JobStore, payload: JobPayload, tmp_path: Path) -> None:
    calls: list[int] = []

    def crash_once(job_payload: JobPayload, **kwargs: Any) -> dict[str, Any]:
        report = run_evaluation(job_payload, **kwargs)  # its episodes are stored
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("the worker crashed after storing")
        return report

    job = _run(store, payload, tmp_path, run_job=crash_once)
    assert len(calls) == 2 and store.get(OWNER, job).attempts == 2
    assert _blob_count(store) == 4
    assert [r[0] for r in _rows(store)] == [job] * 3


def test_a_sweeps_tasks_share_the_nominal_entry(store: JobStore, payload: JobPayload, tmp_path: Path) -> None:
    job = _run(store, payload, tmp_path, fanout=2)
    tasks = store.sweeps.tasks_of(job)
    assert len(tasks) == 2
    rows = _rows(store)
    # Each task ran the nominal condition and its own attacked one; the entry is stored once.
    assert {r[0] for r in rows} == {t.id for t in tasks} and len(rows) == 4
    assert len({r[1] for r in rows}) == 3 and _blob_count(store) == 4
