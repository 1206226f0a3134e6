"""Stand-ins for harvest_core's evaluate, loaded by worker processes with --run-job
tests.workers.fake_jobs:NAME (the repository on PYTHONPATH). Their results depend only on the payload, so a
rerun after a crash must reproduce a clean run's result exactly."""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from typing import Any

from harvest_core.errors import EvaluationCancelled
from harvest_store.blobs import BlobStore
from workers.jobs import JobPayload


def report_like(
    version: str, *, scenario_sha256: str = "0" * 64, policy_sha256: str = "1" * 64, seed: int = 0, episodes: int = 1
) -> dict[str, Any]:
    """A valid SPEC §7 report (one nominal condition, no gate): the API types `result` as the
    Report model, so a stand-in must return one too."""
    ect = {"mean": 10.0, "std": 0.0, "min": 10.0, "max": 10.0, "p50": 10.0, "p95": 10.0, "ci95": [10.0, 10.0]}
    nominal = {
        "attack": "none",
        "epsilon": 0.0,
        "episodes": episodes,
        "ect": ect,
        "completion_rate": 1.0,
        "steps_mean": 10.0,
        "hover_time_mean": 1.0,
        "travel_time_mean": 9.0,
        "target_completion_time_mean": [5.0],
        "degradation": 0.0,
        "action_shift_mean": 0.0,
        "action_shift_max": 0.0,
        "certified_action_shift_max": None,
        "certified_action_shift_ibp_max": None,
        "attack_settings": {},
        "diagnostics": {},
        "sample_trajectory": {"positions": [[[0.0, 0.0]]], "collected": [[0.0]]},
    }
    return {
        "scenario_sha256": scenario_sha256,
        "policy_sha256": policy_sha256,
        "seed": seed,
        "episodes": episodes,
        "version": version,
        "termination": "data",
        "ci_method": "fake",
        "conditions": [nominal],
        "gate": None,
    }


def gated_report(passed: bool | None) -> dict[str, Any]:
    """report_like with a gate (or none), and floats whose spelling differs between json.dumps
    and pydantic (1e-07 / 1e-7), extra keys Report drops, and defaults it fills in."""
    report = report_like("test")
    report["conditions"][0]["degradation"] = 1e-7
    report["conditions"][0]["diagnostics"] = {"kl": 0.1 + 0.2}
    report["extra"] = "dropped"
    del report["ci_method"]
    if passed is not None:
        check = {"attack": "uniform", "epsilon": 0.05, "metric": "degradation", "value": 0.01}
        check |= {"threshold": 0.1, "passed": passed, "message": "ok" if passed else "too slow"}
        report["gate"] = {"passed": passed, "checks": [check]}
    return report


def deterministic_result(payload: JobPayload) -> dict[str, Any]:
    # The payload's digest as the version: a rerun must reproduce exactly this.
    digest = hashlib.sha256(payload.model_dump_json().encode()).hexdigest()
    return report_like(
        f"fake-{digest}",
        scenario_sha256=payload.scenario_sha256,
        policy_sha256=payload.policy_sha256,
        seed=payload.seed,
        episodes=payload.episodes,
    )


def record(
    payload: JobPayload, *, blobs: BlobStore, progress: Callable[[float], None], should_cancel: Callable[[], bool]
) -> dict[str, Any]:
    """Appends one line per execution to $FAKE_JOB_LOG: the test counts executions per job."""
    with open(os.environ["FAKE_JOB_LOG"], "a") as log:
        log.write(f"{payload.seed} {os.getpid()}\n")
    time.sleep(float(os.environ.get("FAKE_JOB_SECONDS", "0.02")))
    progress(1.0)
    return deterministic_result(payload)


def _hold(fraction: float, progress: Callable[[float], None], should_cancel: Callable[[], bool]) -> None:
    """Parks the job once it is a fifth done while the file $FAKE_JOB_HOLD exists, so that a test
    kills its worker mid-job by construction, however slowly a loaded machine runs the test.
    It keeps reporting its progress: the worker writes progress at most every so often."""
    hold = os.environ.get("FAKE_JOB_HOLD")
    while hold and fraction >= 0.2 and os.path.exists(hold) and not should_cancel():
        progress(fraction)
        time.sleep(0.02)


def slow(
    payload: JobPayload, *, blobs: BlobStore, progress: Callable[[float], None], should_cancel: Callable[[], bool]
) -> dict[str, Any]:
    """$FAKE_JOB_SECONDS (default 4) in 40 steps, reporting progress and honouring cancel."""
    steps = 40
    for i in range(steps):
        if should_cancel():
            raise EvaluationCancelled("stopped")
        time.sleep(float(os.environ.get("FAKE_JOB_SECONDS", "4")) / steps)
        progress((i + 1) / steps)
        _hold((i + 1) / steps, progress, should_cancel)
    return deterministic_result(payload)


def slow_real(
    payload: JobPayload, *, blobs: BlobStore, progress: Callable[[float], None], should_cancel: Callable[[], bool]
) -> dict[str, Any]:
    """harvest_core's real evaluation, slowed down at each progress report so that a test can
    kill its worker halfway."""
    from workers.runner import run_evaluation

    def throttled(fraction: float) -> None:
        time.sleep(float(os.environ.get("FAKE_JOB_DELAY", "0.05")))
        progress(fraction)
        _hold(fraction, progress, should_cancel)

    return run_evaluation(payload, blobs=blobs, progress=throttled, should_cancel=should_cancel)
