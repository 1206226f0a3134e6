"""Stand-ins for harvest_core's evaluate, loaded by worker processes with --run-job
fake_jobs:NAME (tests/workers on PYTHONPATH). Their results depend only on the payload, so a
rerun after a crash must reproduce a clean run's result exactly."""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from typing import Any

from harvest_core.errors import EvaluationCancelled
from workers.blobs import BlobStore
from workers.jobs import JobPayload


def deterministic_result(payload: JobPayload) -> dict[str, Any]:
    digest = hashlib.sha256(payload.model_dump_json().encode()).hexdigest()
    return {"digest": digest, "episodes": payload.episodes, "seed": payload.seed}


def record(payload: JobPayload, *, blobs: BlobStore, progress: Callable[[float], None], should_cancel: Callable[[], bool]) -> dict[str, Any]:
    """Appends one line per execution to $FAKE_JOB_LOG: the test counts executions per job."""
    with open(os.environ["FAKE_JOB_LOG"], "a") as log:
        log.write(f"{payload.seed} {os.getpid()}\n")
    time.sleep(float(os.environ.get("FAKE_JOB_SECONDS", "0.02")))
    progress(1.0)
    return deterministic_result(payload)


def slow(payload: JobPayload, *, blobs: BlobStore, progress: Callable[[float], None], should_cancel: Callable[[], bool]) -> dict[str, Any]:
    """$FAKE_JOB_SECONDS (default 4) in 40 steps, reporting progress and honouring cancel."""
    steps = 40
    for i in range(steps):
        if should_cancel():
            raise EvaluationCancelled("stopped")
        time.sleep(float(os.environ.get("FAKE_JOB_SECONDS", "4")) / steps)
        progress((i + 1) / steps)
    return deterministic_result(payload)


def slow_real(payload: JobPayload, *, blobs: BlobStore, progress: Callable[[float], None], should_cancel: Callable[[], bool]) -> dict[str, Any]:
    """harvest_core's real evaluation, slowed down at each progress report so that a test can
    kill its worker halfway."""
    from workers.runner import run_evaluation

    def throttled(fraction: float) -> None:
        time.sleep(float(os.environ.get("FAKE_JOB_DELAY", "0.05")))
        progress(fraction)

    return run_evaluation(payload, blobs=blobs, progress=throttled, should_cancel=should_cancel)
