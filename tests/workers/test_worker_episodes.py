"""The workers keep each condition's per-episode outcomes beside the report (workers.episodes),
on SQLite and PostgreSQL: a whole job and a sweep split into tasks store the same tables, the
single process's exactly, and the report is the one evaluate returns without them."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from harvest_core.evaluation.episodes import EpisodeTable
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.sim.scenario import PRESETS, parse_scenario, scenario_sha256
from harvest_store.blobs import BlobMissing, DatabaseBlobs
from tests.workers.job_helpers import make_payload
from workers.config import WorkerSettings
from workers.episodes import episodes_key, stored_episodes
from workers.jobs import JobPayload, JobStatus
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
        episodes=4,
        seed=5,
    )


def _single(payload: JobPayload, bundle: Any) -> tuple[dict[str, Any], list[EpisodeTable]]:
    tables: list[EpisodeTable] = []
    report = evaluate(
        parse_scenario(payload.scenario),
        bundle,
        attacks=payload.attacks,
        epsilons=payload.epsilons,
        episodes=payload.episodes,
        seed=payload.seed,
        on_episodes=tables.append,
    )
    return report, tables


def _same(a: EpisodeTable, b: EpisodeTable) -> bool:
    names = ("ect", "completed", "steps", "hover_time", "travel_time")
    return (a.attack, a.epsilon) == (b.attack, b.epsilon) and all(
        np.array_equal(getattr(a, n), getattr(b, n)) for n in names
    )


@pytest.mark.parametrize("fanout", [0, 2], ids=["whole", "sweep"])
def test_a_succeeded_job_has_its_conditions_episodes(
    store: JobStore, payload: JobPayload, moving_bundle: Any, tmp_path: Path, fanout: int
) -> None:
    job, _ = store.enqueue(owner=OWNER, payload=payload)
    settings = WorkerSettings(data_dir=tmp_path, lease_seconds=30, poll_seconds=0.05, fanout_min_conditions=fanout)
    worker = Worker(store, settings, worker_id="w")
    while store.get(OWNER, job.id).status is not JobStatus.SUCCEEDED:
        assert worker.run_once(), store.get(OWNER, job.id).error
    if fanout:
        assert len(store.sweeps.tasks_of(job.id)) == 2  # it was split
    report = store.get(OWNER, job.id).result
    single, tables = _single(payload, moving_bundle)
    assert json.dumps(report) == json.dumps(single)  # the report carries no episodes
    blobs = DatabaseBlobs(store.db)
    stored = [stored_episodes(blobs, report, c) for c in report["conditions"]]
    assert len(stored) == 3 and all(_same(s, t) for s, t in zip(stored, tables, strict=True))


def test_the_key_names_what_decides_the_episodes(payload: JobPayload, moving_bundle: Any) -> None:
    report, _ = _single(payload, moving_bundle)
    nominal, attacked = report["conditions"][0], report["conditions"][1]
    keys = {episodes_key(report, nominal), episodes_key(report, attacked)}
    for change in ({"seed": 6}, {"episodes": 5}, {"policy_sha256": "0" * 64}, {"version": "0.0.0"}):
        keys.add(episodes_key({**report, **change}, attacked))
    keys.add(episodes_key(report, {**attacked, "attack_settings": {"other": 1}}))
    assert len(keys) == 7
    assert episodes_key(json.loads(json.dumps(report)), attacked) == episodes_key(report, attacked)
    with pytest.raises(BlobMissing):
        stored_episodes(_EmptyBlobs(), report, attacked)


class _EmptyBlobs:
    def put(self, sha256: str, data: bytes) -> None:
        raise AssertionError("not written")

    def get(self, sha256: str) -> bytes:
        raise BlobMissing(sha256)
