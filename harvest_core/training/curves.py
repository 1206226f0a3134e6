"""Learning curve: one CSV row per PPO update, and a PNG of ECT against env steps.

A run under disruptions adds columns after CURVE_FIELDS, in the order they first appear:
eval_disrupted_ect, eval_score and eval_NAME:EPS (the disrupted evaluation set, at evaluation
updates), worst_NAME and mean_NAME (the adversarial searches, at search updates)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

CURVE_FIELDS: tuple[str, ...] = (
    "update",
    "env_steps",
    "wall_s",
    "steps_per_s",
    "train_ect",
    "train_completion",
    "train_return",
    "eval_ect",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_frac",
    "smooth_div",
    "lr",
)


def columns(rows: Sequence[dict[str, float]]) -> list[str]:
    """CURVE_FIELDS, then every other key of the rows in the order it first appears."""
    names = list(CURVE_FIELDS)
    for row in rows:
        names.extend(k for k in row if k not in names)
    return names


def write_csv(path: Path, rows: Sequence[dict[str, float]]) -> None:
    names = columns(rows)
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k, math.nan)) for k in names})


def _fmt(value: float) -> str:
    if isinstance(value, int):
        return str(value)
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.6g}"


def plot_png(path: Path, rows: Sequence[dict[str, float]], title: str) -> None:
    """Training-episode ECT (stochastic policy, training horizon) and the deterministic
    nominal ECT at evaluation points. Agg backend: no display needed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    xs = [r["env_steps"] for r in rows]
    train = [r.get("train_ect", math.nan) for r in rows]
    ax.plot(xs, train, lw=1, label="training episodes (sampled actions)")
    ev = [(r["env_steps"], r["eval_ect"]) for r in rows if not math.isnan(r.get("eval_ect", math.nan))]
    if ev:
        ax.plot(*zip(*ev, strict=True), "o-", ms=3, label="nominal ECT (mean action)")
    dis = [
        (r["env_steps"], r["eval_disrupted_ect"]) for r in rows if not math.isnan(r.get("eval_disrupted_ect", math.nan))
    ]
    if dis:
        ax.plot(*zip(*dis, strict=True), "s-", ms=3, label="disrupted evaluation set, mean ECT (mean action)")
    finite = [v for v in train + [e for _, e in ev] + [e for _, e in dis] if not math.isnan(v)]
    if finite:
        ax.set_ylim(max(0.0, min(finite) - 1), min(max(finite), 4 * min(finite)) + 1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("ECT")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
