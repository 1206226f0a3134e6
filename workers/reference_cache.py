"""Best known plans (and their proved lower bounds, `harvest bound`) for `"reference": true`
evaluations, cached per scenario sha256 in the blob
store that every worker shares with the API (the database by default, so workers on several
hosts share it too): a scenario is planned once, whichever worker gets its first such job, and
every later report reuses it.

An entry's key is the sha256 of (cache version, scenario sha256): it names its inputs, and its
content is a pure function of them, since the plan is deterministic (fixed seed and budget; the
time limit is in CPU seconds and sized well above what the presets need). So two workers that
race on one scenario store the same bytes, and the store keeps whichever came first.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from harvest_store.blobs import BlobMissing, BlobStore

REFERENCE_SEED = 0
# Bump when the planner, the bound or their budgets change: old entries are then ignored.
# 2: the proved lower bound beside the plan.
CACHE_VERSION = 2


def reference_key(scenario_sha256: str) -> str:
    return hashlib.sha256(f"harvest.reference.v{CACHE_VERSION}|{scenario_sha256}".encode()).hexdigest()


def cached_reference(blobs: BlobStore, scenario: Any, scenario_sha256: str) -> Any:
    """The BestKnown plan of `scenario`: read from the cache, or planned now and stored."""
    from harvest_core.planning.gap import BestKnown, plan_reference

    key = reference_key(scenario_sha256)
    try:
        stored = json.loads(blobs.get(key))
        proved = stored.get("proved_lower_bound")
        return BestKnown(float(stored["ect"]), str(stored["source"]), None if proved is None else float(proved))
    except (BlobMissing, ValueError, KeyError, TypeError):
        pass  # absent or unreadable: plan it
    best = plan_reference(scenario, seed=REFERENCE_SEED)
    source = best.source + " (cached per scenario sha256)"
    entry = {
        "ect": best.ect,
        "source": source,
        "proved_lower_bound": best.proved_lower_bound,
        "scenario_sha256": scenario_sha256,
    }
    blobs.put(key, json.dumps(entry).encode())
    return BestKnown(best.ect, source, best.proved_lower_bound)
