"""One sweep across workers, with the real evaluation on a tiny case, on SQLite and PostgreSQL:
the report assembled from child tasks (run by several workers, one of them crashing; split by
the automatic rule or by the HARVEST_FANOUT_MIN_CONDITIONS override) is the single-worker
report byte for byte, the gate and the robustness radius included. When a sweep is split:
test_sweep_rule.py."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.sim.scenario import PRESETS, scenario_sha256
from harvest_store.blobs import DatabaseBlobs
from tests.workers.job_helpers import make_payload
from workers.config import WorkerSettings
from workers.jobs import JobPayload, JobStatus
from workers.store import JobStore
from workers.worker import Worker

OWNER = "key_a"
REQUEST: dict[str, Any] = {
    "attacks": ["uniform"],
    "epsilons": [0.05, 0.1, 0.2],
    "episodes": 3,
    "seed": 11,
    "gate": {"max_degradation": 0.5},
}
RADIUS = {"attack": "uniform", "max_epsilon": 0.2, "tolerance": 0.1}


@pytest.fixture
def sweep(store: JobStore, moving_bundle: Any, moving_bundle_bytes: bytes) -> JobPayload:
    sha = hashlib.sha256(moving_bundle_bytes).hexdigest()
    DatabaseBlobs(store.db).put(sha, moving_bundle_bytes)
    scenario = PRESETS["paper-4-targets"]
    return make_payload(
        scenario=scenario.model_dump(mode="json"),
        scenario_sha256=scenario_sha256(scenario),
        policy_sha256=sha,
        **REQUEST,
    )


def _worker(store: JobStore, tmp_path: Path, name: str, fanout_min_conditions: int = 2) -> Worker:
    settings = WorkerSettings(
        data_dir=tmp_path, lease_seconds=30, poll_seconds=0.05, fanout_min_conditions=fanout_min_conditions
    )
    return Worker(store, settings, worker_id=name)


def _single_report(payload: JobPayload, bundle: Any) -> str:
    from harvest_core.sim.scenario import parse_scenario

    report = evaluate(
        parse_scenario(payload.scenario),
        bundle,
        attacks=payload.attacks,
        epsilons=payload.epsilons,
        episodes=payload.episodes,
        seed=payload.seed,
        gate=payload.gate,
        attack_settings=payload.attack_settings,
        radius=payload.radius,
    )
    return json.dumps(report)


def test_fan_out_report_equals_the_single_worker_report(
    store: JobStore, sweep: JobPayload, moving_bundle: Any, tmp_path: Path
) -> None:
    # The default settings' rule: an estimate far over 2 s a task, and two live workers.
    job, _ = store.enqueue(owner=OWNER, payload=sweep, estimated_seconds=1000.0)
    workers = [_worker(store, tmp_path, f"w{i}", fanout_min_conditions=0) for i in range(2)]
    for w in workers:
        store.registry.beat(w.worker_id, hostname="h", pid=1, current_job=None)
    assert workers[0].run_once()  # splits it
    tasks = store.sweeps.tasks_of(job.id)
    assert [(t.payload.attacks, t.payload.epsilons, t.payload.gate) for t in tasks] == [
        (["uniform"], [e], None) for e in REQUEST["epsilons"]
    ]
    turn = 0
    while store.get(OWNER, job.id).status is not JobStatus.SUCCEEDED:  # the workers take turns
        assert workers[turn % 2].run_once(), "a worker found nothing to do before the sweep finished"
        turn += 1
    assert turn == len(tasks) + 1  # each task once, then the assembly
    done = store.get(OWNER, job.id)
    assert {t.worker_id for t in store.sweeps.tasks_of(job.id)} == {"w0", "w1"}  # both ran tasks
    assert (done.progress, done.attempts, done.error) == (1.0, 1, None)
    assert json.dumps(done.result) == _single_report(sweep, moving_bundle)


def test_a_crashed_task_is_recovered_and_the_report_is_unchanged(
    store: JobStore, sweep: JobPayload, moving_bundle: Any, tmp_path: Path
) -> None:
    payload = sweep.model_copy(update={"epsilons": [0.1], "radius": RADIUS})  # one condition task, one radius task
    job, _ = store.enqueue(owner=OWNER, payload=payload)
    worker = _worker(store, tmp_path, "w")
    assert worker.run_once()
    assert len(store.sweeps.tasks_of(job.id)) == 2
    crashed = store.claim("crashed-worker", 30)  # a worker takes a task and dies
    assert crashed is not None and crashed.job.parent_id == job.id
    assert store.release_dead_worker("crashed-worker", "its process exited with -9") == 1  # its supervisor
    while store.get(OWNER, job.id).status is not JobStatus.SUCCEEDED:
        assert worker.run_once()
    recovered = next(t for t in store.sweeps.tasks_of(job.id) if t.id == crashed.job.id)
    assert (recovered.status, recovered.attempts) == (JobStatus.SUCCEEDED, 2)
    report = store.get(OWNER, job.id).result
    assert report["robustness_radius"] is not None and report["gate"] is not None
    assert json.dumps(report) == _single_report(payload, moving_bundle)


def test_a_small_or_unsplit_request_runs_whole(sweep: JobPayload) -> None:
    from workers.sweep import parts_of

    def forced(n: int) -> WorkerSettings:
        return WorkerSettings(fanout_min_conditions=n)

    def two() -> int:
        return 2

    assert parts_of(sweep, None, WorkerSettings(), two) is None  # no estimate, no override
    assert parts_of(sweep, None, forced(5), two) is None  # 4 conditions
    assert len(parts_of(sweep, None, forced(4), two) or []) == 3
    nominal = sweep.model_copy(update={"attacks": [], "epsilons": []})
    assert parts_of(nominal, None, forced(2), two) is None and parts_of(nominal, 1e6, WorkerSettings(), two) is None


def test_cancelling_a_split_sweep_stops_its_running_task(store: JobStore, sweep: JobPayload, tmp_path: Path) -> None:
    import threading

    from harvest_core.errors import EvaluationCancelled

    started = threading.Event()

    def until_cancelled(payload: JobPayload, *, should_cancel: Any, **_: Any) -> dict[str, Any]:
        started.set()
        while not should_cancel():  # learnt through the task's heartbeat: its sweep was cancelled
            started.wait(0.05)
        raise EvaluationCancelled("evaluation cancelled")

    job, _ = store.enqueue(owner=OWNER, payload=sweep)
    settings = WorkerSettings(data_dir=tmp_path, lease_seconds=3, poll_seconds=0.05, fanout_min_conditions=2)
    worker = Worker(store, settings, run_job=until_cancelled)
    assert worker.run_once()  # splits it
    thread = threading.Thread(target=worker.run_once)
    thread.start()
    assert started.wait(30)
    assert store.request_cancel(OWNER, job.id).status is JobStatus.RUNNING  # one task still runs
    thread.join(timeout=30)
    assert not thread.is_alive()
    assert [t.status for t in store.sweeps.tasks_of(job.id)] == [JobStatus.CANCELLED] * 3
    assert store.get(OWNER, job.id).status is JobStatus.CANCELLED
