"""One sweep across many workers: an evaluation of many conditions is split into child tasks
in the job store (JobStore.fan_out), which any worker on any host claims like a job; the last
one to finish queues the evaluation again, and whichever worker claims it then assembles the
report from the tasks' reports (harvest_core.sweep: the single-worker report, byte for byte).

A task is an ordinary evaluation payload narrowed to one attack at one epsilon (or to the
radius), so it runs through the same runner as any job, under the same lease, fencing, retry,
cancel and reclaim. Splitting is off unless HARVEST_FANOUT_MIN_CONDITIONS is set: with one
worker it only adds each task's nominal condition (one deterministic episode) and a claim.
"""

from __future__ import annotations

from typing import Any

from harvest_core.sweep import Part, assemble, condition_count, split
from workers.blobs import BlobStore
from workers.jobs import Job, JobPayload, JobStatus
from workers.runner import reference_of


def parts_of(payload: JobPayload, min_conditions: int) -> list[JobPayload] | None:
    """The task payloads of a sweep worth splitting (at least `min_conditions` conditions, or a
    radius beside other conditions); None to run it whole. 0 turns splitting off."""
    conditions = condition_count(payload.attacks, payload.epsilons)
    if min_conditions <= 0 or conditions + (payload.radius is not None) < max(2, min_conditions):
        return None
    parts = split(payload.attacks, payload.epsilons, payload.attack_settings, payload.gate, payload.radius, payload.reference)
    return [_task_payload(payload, part) for part in parts] if len(parts) > 1 else None


def _task_payload(payload: JobPayload, part: Part) -> JobPayload:
    return payload.model_copy(
        update={
            "attacks": part.attacks,
            "epsilons": part.epsilons,
            "attack_settings": part.attack_settings,
            "gate": part.gate,
            "radius": part.radius,
            "reference": part.reference,
        }
    )


def assemble_report(payload: JobPayload, tasks: list[Job], blobs: BlobStore) -> dict[str, Any]:
    """The evaluation's report from its tasks' (all succeeded: the store queues it only then)."""
    from harvest_core.scenario import parse_scenario

    if not tasks or any(t.status is not JobStatus.SUCCEEDED or t.result is None for t in tasks):
        raise RuntimeError("a sweep was queued for assembly before all its tasks succeeded")
    return assemble(
        [t.result for t in tasks if t.result is not None],
        parse_scenario(payload.scenario),
        attacks=payload.attacks,
        epsilons=payload.epsilons,
        gate=payload.gate,
        reference=reference_of(payload, blobs),
    )
