"""Each condition's per-episode outcomes (harvest_core.evaluation.episodes), kept in the blob
store beside the job's report, which stays the SPEC §7 report it is: the API's
GET /v1/evaluations/{id}/episodes.csv reads them back.

An entry's key is the sha256 of what decides the condition's episodes: the report's scenario,
policy, seed, episode count and code version, and the condition's attack, epsilon and settings
(SPEC §6: each condition draws from its own generator, seeded from these). Its content is a pure
function of them, so a sweep's tasks, a retried attempt and a later identical job all write the
same bytes under the same key, and the store keeps whichever came first; the nominal condition,
which every task of a sweep runs, is stored once.

Which job stored which entry is a row of harvest_store.tables.episode_blobs (`record_episodes`),
so that the entries count toward their owner's storage quota (service.quotas), each distinct one
once, however many jobs, attempts or sweep tasks wrote it.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError

from harvest_store.blobs import BlobMissing, BlobStore
from harvest_store.db import Database
from harvest_store.tables import episode_blobs

if TYPE_CHECKING:
    from harvest_core.evaluation.episodes import EpisodeTable

# Bump when what is stored changes: old entries are then not found (the route says so).
KEY_VERSION = 1
_REPORT_FIELDS = ("scenario_sha256", "policy_sha256", "seed", "episodes", "version", "termination")


def episodes_key(report: dict[str, Any], condition: dict[str, Any]) -> str:
    """The blob name of one condition's episodes.

    Args:
        report: the SPEC §7 report, as stored (its identity fields are read).
        condition: one of its conditions.

    Returns:
        A sha256 hex digest (the blob stores' name form)."""
    identity = {
        "key": f"harvest.episodes.v{KEY_VERSION}",
        **{k: report.get(k) for k in _REPORT_FIELDS},
        **{k: condition.get(k) for k in ("attack", "epsilon", "attack_settings")},
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def keep_episodes(blobs: BlobStore, report: dict[str, Any], tables: Iterable[EpisodeTable]) -> None:
    """Store each table under its condition's key (a table of no condition of `report` is a bug:
    RuntimeError)."""
    from harvest_core.evaluation.episodes import encode

    by_condition = {(c["attack"], c["epsilon"]): c for c in report["conditions"]}
    for table in tables:
        condition = by_condition.get((table.attack, table.epsilon))
        if condition is None:
            raise RuntimeError(f"episodes of {table.attack} at {table.epsilon} belong to no condition of the report")
        blobs.put(episodes_key(report, condition), encode(table))


def stored_episodes(blobs: BlobStore, report: dict[str, Any], condition: dict[str, Any]) -> EpisodeTable:
    """One condition's stored episodes.

    Raises:
        BlobMissing: none stored (the job ran before they were kept, or on a worker that did
            not keep them).
        HarvestError: stored but unreadable (damaged)."""
    from harvest_core.evaluation.episodes import decode

    return decode(blobs.get(episodes_key(report, condition)))


def record_episodes(db: Database, blobs: BlobStore, *, job_id: str, owner: str, report: dict[str, Any]) -> int:
    """Record which of `report`'s conditions' entries the job stored, with their sizes, for the
    owner's storage quota. The sizes are read back from the store, whichever kind it is, rather
    than handed over by the runner, so that a job's runner (workers.runner.RunJob) stays a payload
    in and a report out.

    Args:
        db: the job store's database.
        blobs: the store the runner wrote the entries to.
        job_id: the job whose run produced `report` (an evaluation or a sweep's task).
        owner: its owner.
        report: the report (or a sweep task's part-report) the run returned.

    Returns:
        How many rows were added: 0 for entries already recorded for this job (a retried
        attempt, a worker that took over), and for conditions without stored episodes (a
        runner that keeps none)."""
    conditions = report.get("conditions") if isinstance(report, dict) else None
    sizes: dict[str, int] = {}
    for condition in conditions if isinstance(conditions, list) else []:
        if not isinstance(condition, dict):
            continue  # not a report of the core's (a test's runner): nothing of it was stored
        key = episodes_key(report, condition)
        try:
            sizes[key] = len(blobs.get(key))
        except BlobMissing:
            continue
    if not sizes:
        return 0
    with db.read() as conn:
        known = set(
            conn.scalars(
                select(episode_blobs.c.sha256).where(
                    episode_blobs.c.job_id == job_id, episode_blobs.c.sha256.in_(sorted(sizes))
                )
            )
        )
    rows = [
        {"job_id": job_id, "sha256": key, "owner": owner, "size_bytes": size, "created_at": time.time()}
        for key, size in sorted(sizes.items())
        if key not in known
    ]
    if not rows:
        return 0
    try:
        with db.write() as conn:
            conn.execute(insert(episode_blobs), rows)
    except IntegrityError:
        return 0  # another attempt at this job (a stale lease) recorded the same entries first
    return len(rows)


__all__ = ["KEY_VERSION", "BlobMissing", "episodes_key", "keep_episodes", "record_episodes", "stored_episodes"]
