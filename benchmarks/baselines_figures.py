"""Figures of docs/baselines.md, like the paper's Figs. 3-5: for one scenario, each method's
trajectories over the map (targets, the disc where a target's rate is >= 0.01, every agent's
path) and the per-target completion times as grouped bars.

    python benchmarks/baselines_figures.py --scenario preset:paper-4-targets \\
        --run planner=plan4.json --run "A*=astar4.json" --run PPO=report4.json --out docs/figures/paper-4

Each --run is LABEL=FILE, FILE the JSON of `harvest plan` / `harvest baseline ...` (its
`actions` are replayed by the exact simulator here) or an evaluation report (its nominal
`sample_trajectory` and `target_completion_time_mean`). Writes OUT-trajectories.png and
OUT-completion.png.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

from harvest_core.sim.scenario import Scenario, load_scenario  # noqa: E402
from harvest_core.sim.simulate import simulate  # noqa: E402

RATE_FLOOR = 0.01  # the paper's "effective communication range"


def trajectory_of(scenario: Scenario, data: dict[str, Any]) -> tuple[list, list[float], float]:
    """(positions per step [N+1][M][2], per-target completion times, ECT) of a run file."""
    if "conditions" in data:  # an evaluation report: its nominal condition
        nominal = data["conditions"][0]
        return nominal["sample_trajectory"]["positions"], nominal["target_completion_time_mean"], nominal["ect"]["mean"]
    actions = [[tuple(pair) for pair in row] for row in data["actions"]]
    result = simulate(scenario, actions)
    return result["positions"], result["target_completion_times"], result["ect"]


def range_radius(bandwidth: float, k: float, height: float) -> float:
    """Ground distance at which B log2(1 + K / (d^2 + h^2)) falls to RATE_FLOOR."""
    d_sq = k / (2.0 ** (RATE_FLOOR / bandwidth) - 1.0) - height * height
    return math.sqrt(max(d_sq, 0.0))


def draw(scenario: Scenario, runs: list[tuple[str, dict[str, Any]]], out: str) -> list[str]:
    parsed = [(label, *trajectory_of(scenario, data)) for label, data in runs]
    fig, axes = plt.subplots(1, len(parsed), figsize=(4.2 * len(parsed), 4.4), squeeze=False)
    for ax, (label, positions, _, ect) in zip(axes[0], parsed, strict=True):
        for t in scenario.targets:
            # Outlines: with the presets' channel the rate >= 0.01 discs are wider than the map.
            ax.add_patch(
                plt.Circle(
                    t.position,
                    range_radius(t.bandwidth, t.k, scenario.height),
                    facecolor="tab:red",
                    alpha=0.04,
                    edgecolor="tab:red",
                    linestyle="--",
                )
            )
            ax.plot(*t.position, marker="*", color="tab:red", markersize=12)
        for j, agent in enumerate(scenario.agents):
            xs = [step[j][0] for step in positions]
            ys = [step[j][1] for step in positions]
            ax.plot(xs, ys, marker="o", markersize=2.5, linewidth=1.2, label=f"agent {j + 1}")
            ax.plot(*agent.start, marker="o", color="tab:blue", markersize=6)
            ax.plot(*agent.final, marker="x", color="tab:blue", markersize=9)
        if scenario.bounds is not None:
            ax.set_xlim(*scenario.bounds[0])
            ax.set_ylim(*scenario.bounds[1])
        ax.set_aspect("equal")
        ax.set_title(f"{label}: ECT {ect:.2f}")
        ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(scenario.name)
    fig.tight_layout()
    paths = [f"{out}-trajectories.png", f"{out}-completion.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * scenario.n_targets, 3.6))
    width = 0.8 / len(parsed)
    for r, (label, _, times, _) in enumerate(parsed):
        xs = [i + (r - (len(parsed) - 1) / 2) * width for i in range(scenario.n_targets)]
        ax.bar(xs, times, width=width, label=label)
    ax.set_xticks(range(scenario.n_targets), [f"target {i + 1}" for i in range(scenario.n_targets)])
    ax.set_ylabel("completion time")
    ax.set_title(f"{scenario.name}: per-target completion time")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", required=True)
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=FILE")
    parser.add_argument("--out", required=True, help="path prefix of the PNG files")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    runs = []
    for item in args.run:
        label, _, path = item.partition("=")
        runs.append((label, json.loads(Path(path).read_text())))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    for path in draw(scenario, runs, args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
