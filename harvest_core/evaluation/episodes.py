"""Per-episode outcomes of a condition, beside the report rather than in it: the SPEC §7 report
keeps its summaries (mean, interval, quantiles) and stays as it is, while a reader who wants the
distribution itself (a histogram, a test of their own) takes these rows.

`evaluate(..., on_episodes=...)` hands over one `EpisodeTable` per condition of the request (not
the radius's probes), in the report's order; `episodes_csv` writes them, and `encode`/`decode`
carry one through a byte store (the workers keep them next to the report, workers.episodes).
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from harvest_core.errors import HarvestError

FORMAT = "harvest.episodes.v1"
# The CSV's columns, in order: which condition, which of its episodes (0-based), and that
# episode's SPEC §4 accounting.
COLUMNS = ("attack", "epsilon", "episode", "ect", "completed", "steps", "hover_time", "travel_time")
_NUMBERS = ("ect", "completed", "steps", "hover_time", "travel_time")


@dataclass(frozen=True, eq=False)
class EpisodeTable:
    """One condition's episodes: column arrays of equal length, episode i at index i."""

    attack: str
    epsilon: float
    ect: np.ndarray  # float64, N + hover_time + travel_time (SPEC §4)
    completed: np.ndarray  # bool, done within max_steps
    steps: np.ndarray  # int64
    hover_time: np.ndarray  # float64
    travel_time: np.ndarray  # float64

    @classmethod
    def of(cls, attack: str, epsilon: float, outcome: Any) -> EpisodeTable:
        """The table of a scored condition's outcome (harvest_core.sim.accounting.EpisodeOutcome),
        copied out of its tensors."""
        return cls(
            attack,
            float(epsilon),
            outcome.ect.double().numpy().copy(),
            outcome.completed.numpy().astype(bool),
            outcome.steps.numpy().astype(np.int64),
            outcome.hover_time.double().numpy().copy(),
            outcome.travel_time.double().numpy().copy(),
        )

    def __len__(self) -> int:
        return len(self.ect)

    def rows(self) -> Iterable[tuple[str, ...]]:
        """The CSV rows, as text: floats in their shortest exact form (they read back to the
        same float64), `completed` as 1 or 0."""
        attack, epsilon = self.attack, repr(self.epsilon)
        columns = zip(
            self.ect.tolist(),
            self.completed.tolist(),
            self.steps.tolist(),
            self.hover_time.tolist(),
            self.travel_time.tolist(),
            strict=True,
        )
        for i, (ect, done, steps, hover, travel) in enumerate(columns):
            yield attack, epsilon, str(i), repr(ect), "1" if done else "0", str(steps), repr(hover), repr(travel)


def episodes_csv(tables: Iterable[EpisodeTable]) -> str:
    """The tables as one CSV (header COLUMNS, then every table's rows in the order given).

    Args:
        tables: conditions' episode tables, e.g. those evaluate's on_episodes received.

    Returns:
        The CSV text, "\\n" line ends. Attack names are registry names (letters, digits, _ -),
        so no cell needs quoting.

    Example:
        >>> import numpy as np
        >>> t = EpisodeTable("pgd", 0.05, np.array([31.5, 40.25]), np.array([True, False]),
        ...                  np.array([20, 24]), np.array([8.5, 9.0]), np.array([3.0, 7.25]))
        >>> print(episodes_csv([t]), end="")
        attack,epsilon,episode,ect,completed,steps,hover_time,travel_time
        pgd,0.05,0,31.5,1,20,8.5,3.0
        pgd,0.05,1,40.25,0,24,9.0,7.25
    """
    lines = [",".join(COLUMNS)]
    for table in tables:
        lines.extend(",".join(row) for row in table.rows())
    return "\n".join(lines) + "\n"


def encode(table: EpisodeTable) -> bytes:
    """One table as gzip'd JSON (floats exact), to store beside its report."""
    body = {"format": FORMAT, "attack": table.attack, "epsilon": table.epsilon}
    body.update({name: getattr(table, name).tolist() for name in _NUMBERS})
    return gzip.compress(json.dumps(body, separators=(",", ":")).encode(), compresslevel=6, mtime=0)


def decode(data: bytes) -> EpisodeTable:
    """The table `encode` wrote.

    Raises:
        HarvestError: the bytes are not such a table (another format, damaged, columns of
            unequal length)."""
    try:
        body = json.loads(gzip.decompress(data))
        if body.get("format") != FORMAT:
            raise ValueError(f"format {body.get('format')!r}, not {FORMAT}")
        table = EpisodeTable(
            str(body["attack"]),
            float(body["epsilon"]),
            np.asarray(body["ect"], dtype=np.float64),
            np.asarray(body["completed"], dtype=bool),
            np.asarray(body["steps"], dtype=np.int64),
            np.asarray(body["hover_time"], dtype=np.float64),
            np.asarray(body["travel_time"], dtype=np.float64),
        )
    except (OSError, EOFError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise HarvestError(f"stored episodes are unreadable: {exc}") from None
    if len({len(getattr(table, name)) for name in _NUMBERS}) != 1:
        raise HarvestError("stored episodes are unreadable: columns of unequal length")
    return table
