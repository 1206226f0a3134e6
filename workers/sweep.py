"""One sweep across many workers: an evaluation of many conditions is split into child tasks
in the job store (JobStore.sweeps.fan_out), which any worker on any host claims like a job; the last
one to finish queues the evaluation again, and whichever worker claims it then assembles the
report from the tasks' reports (harvest_core.evaluation.sweep: the single-worker report, byte for byte).

A task is an ordinary evaluation payload narrowed to one attack at one epsilon (or to the
radius), so it runs through the same runner as any job, under the same lease, fencing, retry,
cancel and reclaim. Each task adds its nominal condition (one deterministic episode) and a
claim, so `parts_of` splits only where that pays: see its rule.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from harvest_core.evaluation.sweep import Part, assemble, condition_count, split
from harvest_store.blobs import BlobStore
from workers.config import WorkerSettings
from workers.jobs import Job, JobPayload, JobStatus
from workers.runner import reference_of


def parts_of(
    payload: JobPayload, estimated_seconds: float | None, settings: WorkerSettings, live_workers: Callable[[], int]
) -> list[JobPayload] | None:
    """The task payloads of an evaluation to split, or None to run it whole. The one rule:

    - it has two parts at least (two attack conditions, or a radius beside one), else whole;
    - HARVEST_FANOUT_MIN_CONDITIONS=N (N >= 1), an explicit override, decides alone: split at
      max(N, 2) conditions or more (nominal + each attack at each epsilon; a radius counts one);
    - otherwise split when the cost model's estimate at submission is at least
      HARVEST_FANOUT_MIN_TASK_SECONDS per task, so that the tasks' overhead is a small part of
      the work, and more than one worker is live, since with one, splitting only adds that
      overhead. A job with no estimate (from before the cost model) runs whole.

    `live_workers` (a query) is asked last, only for a sweep that passes the rest."""
    if payload.certify_ect:
        # The certified block spans every condition (brackets per epsilon, one radius): whole.
        return None
    conditions = condition_count(payload.attacks, payload.epsilons, payload.attack_epsilons) + (
        payload.radius is not None
    )
    forced = settings.fanout_min_conditions > 0
    if conditions < (max(2, settings.fanout_min_conditions) if forced else 2):
        return None
    if not forced and estimated_seconds is None:
        return None
    parts = split(
        payload.attacks,
        payload.epsilons,
        payload.attack_settings,
        payload.gate,
        payload.radius,
        payload.reference,
        payload.attack_epsilons,
    )
    if len(parts) < 2:
        return None
    if not forced and (
        estimated_seconds is None
        or estimated_seconds < len(parts) * settings.fanout_min_task_seconds
        or live_workers() < 2
    ):
        return None
    return [_task_payload(payload, part) for part in parts]


def _task_payload(payload: JobPayload, part: Part) -> JobPayload:
    return payload.model_copy(
        update={
            "attacks": part.attacks,
            "epsilons": part.epsilons,
            "attack_epsilons": None,  # a part is one condition, its epsilon in `epsilons`
            "attack_settings": part.attack_settings,
            "gate": part.gate,
            "radius": part.radius,
            "reference": part.reference,
        }
    )


def assemble_report(payload: JobPayload, tasks: list[Job], blobs: BlobStore) -> dict[str, Any]:
    """The evaluation's report from its tasks' (all succeeded: the store queues it only then)."""
    from harvest_core.sim.scenario import parse_scenario

    if not tasks or any(t.status is not JobStatus.SUCCEEDED or t.result is None for t in tasks):
        raise RuntimeError("a sweep was queued for assembly before all its tasks succeeded")
    return assemble(
        [t.result for t in tasks if t.result is not None],
        parse_scenario(payload.scenario),
        attacks=payload.attacks,
        epsilons=payload.epsilons,
        gate=payload.gate,
        reference=reference_of(payload, blobs),
        attack_epsilons=payload.attack_epsilons,
    )
