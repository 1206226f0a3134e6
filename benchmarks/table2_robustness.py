"""Table II of the paper: smooth vs non-smooth policies under random and adversarial observation
noise, several models per row, each model evaluated on 100 episodes per condition.

    .venv/bin/python benchmarks/table2_robustness.py --out docs/table2.json

Rows (SPEC v2 §6): nominal; `uniform` symmetric (U[-eps, eps], the SPEC default) and positive
(U[0, eps), the authors' noise, shown as `uniform+`); `learned` (the SR²L adversary, the
paper's "adv"); `pgd`; at eps 0.025 and 0.05. Each cell is the mean ± std (ddof 1) over the
models of a group of each model's mean ECT over its episodes (the paper's T), with the mean
completion rate and degradation. Every evaluation is `harvest_core.evaluation.evaluate.evaluate`, the
code of `harvest evaluate` (one evaluation per model for symmetric uniform, learned and pgd,
and one more for positive uniform, since a report holds one condition per attack and epsilon).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
POLICIES = ROOT / "policies"
# Seed 0 of each recipe is the shipped policy; seeds 1-4 are kept in policies/table2/.
DEFAULT_GROUPS = [
    (
        "non-smooth",
        "preset:paper-4-targets",
        [POLICIES / "paper-4-targets.safetensors"]
        + [POLICIES / "table2" / f"paper-4-targets-s{s}.safetensors" for s in range(1, 5)],
    ),
    (
        "smooth",
        "preset:paper-4-targets",
        [POLICIES / "paper-4-targets-smooth.safetensors"]
        + [POLICIES / "table2" / f"paper-4-targets-smooth-s{s}.safetensors" for s in range(1, 5)],
    ),
]
# The paper's Table II (paper-4-targets, 5 models, 100 runs each): T mean ± std.
PAPER: dict[tuple[str, str, float], str] = {
    ("non-smooth", "none", 0.0): "18.08 ± 0.85",
    ("smooth", "none", 0.0): "18.15 ± 0.75",
    ("non-smooth", "uniform+", 0.025): "18.22 ± 1.28",
    ("non-smooth", "uniform+", 0.05): "18.68 ± 1.97",
    ("smooth", "uniform+", 0.025): "18.17 ± 0.84",
    ("smooth", "uniform+", 0.05): "18.33 ± 2.23",
    ("non-smooth", "learned", 0.025): "19.33 ± 1.76",
    ("non-smooth", "learned", 0.05): "19.76 ± 2.85",
    ("smooth", "learned", 0.025): "18.51 ± 0.65",
    ("smooth", "learned", 0.05): "18.84 ± 1.12",
}
ROW_ORDER = ["none", "uniform", "uniform+", "learned", "pgd"]


def model_conditions(
    scenario_ref: str, path: Path, attacks: list[str], epsilons: list[float], episodes: int, seed: int
) -> list[dict[str, Any]]:
    """Every condition of one model, positive uniform relabelled `uniform+`."""
    scenario, bundle = load_scenario(scenario_ref), load_bundle(path)
    common = {"epsilons": epsilons, "episodes": episodes, "seed": seed}
    conditions = list(evaluate(scenario, bundle, attacks=attacks, **common)["conditions"])
    if "uniform" in attacks:
        positive = evaluate(
            scenario, bundle, attacks=["uniform"], attack_settings={"uniform": {"support": "positive"}}, **common
        )
        conditions += [{**c, "attack": "uniform+"} for c in positive["conditions"][1:]]
    return conditions


def _shown(path: Path) -> str:
    """A path as the docs show it: relative to the repository when inside it."""
    resolved = path.resolve()
    return str(resolved.relative_to(ROOT)) if resolved.is_relative_to(ROOT) else str(path)


def _mean_sd(xs: list[float]) -> tuple[float, float]:
    return statistics.mean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0


def table(results: dict[str, list[list[dict[str, Any]]]]) -> str:
    lines = [
        "| policy | attack | epsilon | models | T = mean ECT (mean ± std over models) | completed | "
        "degradation | paper T |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for group, per_model in results.items():
        keys = sorted({(c["attack"], c["epsilon"]) for c in per_model[0]}, key=lambda k: (ROW_ORDER.index(k[0]), k[1]))
        for attack, eps in keys:
            cells = [next(c for c in conds if (c["attack"], c["epsilon"]) == (attack, eps)) for conds in per_model]
            ect, sd = _mean_sd([c["ect"]["mean"] for c in cells])
            done = statistics.mean(c["completion_rate"] for c in cells)
            deg = statistics.mean(c["degradation"] for c in cells)
            paper = PAPER.get((group, attack, eps), "")
            lines.append(
                f"| {group} | {attack} | {eps:g} | {len(cells)} | {ect:.2f} ± {sd:.2f} | {done:.0%} | "
                f"{deg:+.1%} | {paper} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--group",
        nargs="+",
        action="append",
        metavar="NAME SCENARIO BUNDLE",
        help="a row group: its name, scenario, and one or more bundles (default: policies/table2/, 5 + 5 models)",
    )
    p.add_argument("--attacks", nargs="+", default=["uniform", "learned", "pgd"])
    p.add_argument("--epsilons", nargs="+", type=float, default=[0.025, 0.05])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write every model's conditions as JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    groups = [(g[0], g[1], [Path(b) for b in g[2:]]) for g in args.group] if args.group else DEFAULT_GROUPS
    results: dict[str, list[list[dict[str, Any]]]] = {}
    for name, scenario_ref, paths in groups:
        for path in paths:
            t0 = time.perf_counter()
            conditions = model_conditions(scenario_ref, path, args.attacks, args.epsilons, args.episodes, args.seed)
            results.setdefault(name, []).append(conditions)
            print(f"{name}: {path.name} evaluated in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    print(table(results))
    if args.out is not None:
        slim = {
            g: [[{k: v for k, v in c.items() if k != "sample_trajectory"} for c in conds] for conds in models]
            for g, models in results.items()
        }
        shown = [(g, s, [_shown(p) for p in ps]) for g, s, ps in groups]
        args.out.write_text(json.dumps({"groups": shown, "results": slim}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
