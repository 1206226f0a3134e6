"""Scenario families (issue 15): sensor networks of any size, generated from a seed.

`family_scenario(agents, targets, layout, seed)` returns a SPEC §1 scenario as a plain dict
(harvest_core.sim.scenario validates it; this module imports nothing of it at load time, so that
scenario.py can build its larger presets from here without a circular import).

The numbers are the paper's, scaled: targets hold 3 to 6 units of data with bandwidths 0.5
to 2.5 and k 0.7 (Sec. IV-A), agents fly at height 0.5 with rho_max 1. The field grows with
the number of targets so that their density stays the paper's (5 targets on 10 x 10), and
max_steps with the field's side (100 steps for a side of 10), so that a policy has time to
cross it a few times. Agents start spread along the west edge and end spread along the east
edge: every mission crosses the field, as the paper's do.

Layouts (where the targets are):
- uniform: independently uniform over the field.
- clustered: around a few centres (about sqrt(T) / 2), each a normal blob.
- grid: on a regular grid of cells, filled row by row (no randomness in the positions).
- corridor: a field four times longer than wide (a pipeline, a road), targets in its middle
  band; the agents fly it end to end.

Every draw comes from one numpy Generator seeded with `seed`, in a fixed order: the same
arguments give the same scenario, bit for bit.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal

from harvest_core.errors import ScenarioError

if TYPE_CHECKING:  # numpy is imported when a scenario is made, not by `harvest --help`
    import numpy as np

Layout = Literal["uniform", "clustered", "grid", "corridor"]
LAYOUTS: tuple[Layout, ...] = ("uniform", "clustered", "grid", "corridor")
MAX_FAMILY_AGENTS = 256
MAX_FAMILY_TARGETS = 4096
MAX_SEED = 2**63 - 1

PAPER_SIDE, PAPER_TARGETS, PAPER_STEPS = 10.0, 5, 100
DATA_RANGE = (3.0, 6.0)
BANDWIDTH_RANGE = (0.5, 2.5)
K, HEIGHT, RHO_MAX, ARRIVE_TOL = 0.7, 0.5, 1.0, 0.05
DECIMALS = 2  # positions and data are rounded so that the JSON stays readable


def _field(layout: Layout, targets: int) -> tuple[float, float]:
    """(width, height) of the field: the paper's area per target, a corridor 4 x 1."""
    area = PAPER_SIDE**2 * max(targets, PAPER_TARGETS) / PAPER_TARGETS
    if layout == "corridor":
        height = math.sqrt(area / 4)
        return round(4 * height, 1), round(height, 1)
    side = round(math.sqrt(area), 1)
    return side, side


def _positions(layout: Layout, n: int, width: float, height: float, rng: np.random.Generator) -> np.ndarray:
    import numpy as np

    # A margin of 5 % keeps targets off the boundary the agents start and end on.
    lo = np.array([0.05 * width, 0.05 * height])
    hi = np.array([0.95 * width, 0.95 * height])
    if layout == "uniform":
        return rng.uniform(lo, hi, size=(n, 2))
    if layout == "clustered":
        k = max(1, round(math.sqrt(n) / 2))
        centres = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), size=(k, 2))
        owner = rng.integers(0, k, size=n)
        spread = 0.06 * min(width, height)
        return np.clip(centres[owner] + rng.normal(0.0, spread, size=(n, 2)), lo, hi)
    if layout == "grid":
        cols = math.ceil(math.sqrt(n * width / height))
        rows = math.ceil(n / cols)
        i = np.arange(n)
        # Cell centres: (c + 0.5) / cols of the span between the margins.
        x = lo[0] + (i % cols + 0.5) / cols * (hi[0] - lo[0])
        y = lo[1] + (i // cols + 0.5) / rows * (hi[1] - lo[1])
        return np.stack([x, y], axis=1)
    if layout == "corridor":
        band = np.array([0.3 * height, 0.7 * height])  # the middle 40 % of the width
        x = rng.uniform(lo[0], hi[0], size=n)
        y = rng.uniform(band[0], band[1], size=n)
        return np.stack([x, y], axis=1)
    raise ScenarioError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")


def _edge(n: int, height: float, rng: np.random.Generator, shuffle: bool) -> np.ndarray:
    """n ordinates spread evenly over an edge of length `height` (in a random order)."""
    import numpy as np

    ys = (np.arange(n) + 0.5) / n * height
    return rng.permutation(ys) if shuffle else ys


def check_family_arguments(agents: Any, targets: Any, layout: Any, seed: Any) -> None:
    """ScenarioError naming the first bad argument (the CLI prints it, exit 2)."""
    for name, value, top in (("agents", agents, MAX_FAMILY_AGENTS), ("targets", targets, MAX_FAMILY_TARGETS)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
            raise ScenarioError(f"{name} must be an integer from 1 to {top}, got {value!r}")
    if layout not in LAYOUTS:
        raise ScenarioError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ScenarioError(f"seed must be an integer from 0 to 2^63 - 1, got {seed!r}")


def family_scenario(
    agents: int, targets: int, layout: Layout = "uniform", seed: int = 0, name: str | None = None
) -> dict[str, Any]:
    """A SPEC §1 scenario (as a dict) of `agents` drones and `targets` sensors."""
    import numpy as np

    check_family_arguments(agents, targets, layout, seed)
    rng = np.random.default_rng(seed)
    width, height = _field(layout, targets)
    xy = _positions(layout, targets, width, height, rng)
    data = rng.uniform(*DATA_RANGE, size=targets)
    bandwidth = rng.uniform(*BANDWIDTH_RANGE, size=targets)
    starts = _edge(agents, height, rng, shuffle=False)
    finals = _edge(agents, height, rng, shuffle=True)
    side = max(width, height)
    # Rounded up to a multiple of 50: a field twice the paper's side gets 200 steps.
    max_steps = int(50 * math.ceil(PAPER_STEPS * side / PAPER_SIDE / 50))
    return {
        "name": name or f"{layout}-{agents}x{targets}-seed{seed}",
        "targets": [
            {
                "position": [round(float(x), DECIMALS), round(float(y), DECIMALS)],
                "data": round(float(d), DECIMALS),
                "bandwidth": round(float(b), DECIMALS),
                "k": K,
            }
            for (x, y), d, b in zip(xy, data, bandwidth, strict=True)
        ],
        "agents": [
            {"start": [0.0, round(float(s), DECIMALS)], "final": [width, round(float(f), DECIMALS)]}
            for s, f in zip(starts, finals, strict=True)
        ],
        "height": HEIGHT,
        "rho_max": RHO_MAX,
        "max_steps": max_steps,
        "arrive_tol": ARRIVE_TOL,
        "termination": "data",
        "bounds": [[0.0, width], [0.0, height]],
    }


# The larger presets (SPEC §1's `preset:NAME`), for benchmarks and docs: (agents, targets,
# layout, seed). field-10x60 is the 10 x 60 network; clusters-16x64 sits at the
# service's default size limits (16 agents, 64 targets).
FAMILY_PRESETS: dict[str, tuple[int, int, Layout, int]] = {
    "field-10x60": (10, 60, "uniform", 0),
    "clusters-16x64": (16, 64, "clustered", 0),
}
