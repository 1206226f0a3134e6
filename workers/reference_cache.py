"""Best known plans for `"reference": true` evaluations, cached per scenario sha256 under
HARVEST_DATA_DIR, which every worker shares with the API (policies live there too): a scenario
is planned once, whichever worker gets its first such job, and every later report reuses it.

The plan is deterministic (fixed seed and budget; its time limit is in CPU seconds and sized
well above what the presets need), so two workers that race on the same scenario write the
same content; the write is atomic (rename), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

REFERENCE_SEED = 0
CACHE_VERSION = 1  # bump when the planner or its budget changes: old entries are then ignored


def reference_path(data_dir: Path, scenario_sha256: str) -> Path:
    return Path(data_dir) / "references" / f"{scenario_sha256}.v{CACHE_VERSION}.json"


def cached_reference(data_dir: Path, scenario: Any, scenario_sha256: str) -> Any:
    """The BestKnown plan of `scenario`: read from the cache, or planned now and stored."""
    from harvest_core.planning.gap import BestKnown, plan_reference

    path = reference_path(data_dir, scenario_sha256)
    try:
        stored = json.loads(path.read_text())
        return BestKnown(float(stored["ect"]), str(stored["source"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass  # absent or unreadable: plan it
    best = plan_reference(scenario, seed=REFERENCE_SEED)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as handle:
        json.dump({"ect": best.ect, "source": best.source + " (cached per scenario sha256)", "scenario_sha256": scenario_sha256}, handle)
    os.replace(tmp, path)
    return BestKnown(best.ect, best.source + " (cached per scenario sha256)")
