"""Helpers for the worker tests (`from tests.workers.job_helpers import ...`)."""

from __future__ import annotations

from workers.jobs import JobPayload


def make_payload(n: int = 0, **changes: object) -> JobPayload:
    base = {
        "scenario": {"name": f"s{n}"},
        "scenario_ref": "preset:paper-4-targets",
        "scenario_sha256": "0" * 64,
        "policy_id": "po_" + "0" * 24,
        "policy_sha256": "1" * 64,
        "episodes": 1 + n,
        "seed": n,
    }
    return JobPayload.model_validate(base | changes)
