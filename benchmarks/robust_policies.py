"""The plain, smooth and robust shipped policies side by side on every disruption (issue 22's
table), through the evaluator that `harvest evaluate` runs.

    python benchmarks/robust_policies.py --out /tmp/robust [--presets paper-4-targets ...]
        [--variants plain smooth robust] [--episodes 100]

Writes OUT/robust_policies.json (every condition's figures) and OUT/robust_policies.md (the
table, each figure as a ratio to the policy's own nominal ECT, and the issue's required checks
on the robust policies). Deterministic conditions run one episode (the evaluator counts it as
many); random ones `--episodes`, seed 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harvest_core.evaluation.evaluate import evaluate  # noqa: E402
from harvest_core.policies.bundle import load_bundle  # noqa: E402
from harvest_core.sim.scenario import load_scenario  # noqa: E402

# (label, attack, epsilon, statistic): statistic "mean" of the condition's ECT, or "worst"
# (the condition's worst_case ECT: every vertex for environment-worst, the worst agent for failure).
ROWS: tuple[tuple[str, str, float, str], ...] = (
    ("observation noise, uniform eps 0.05", "uniform", 0.05, "mean"),
    ("largest action change, pgd eps 0.05", "pgd", 0.05, "mean"),
    ("wind, action-uniform 0.05", "action-uniform", 0.05, "mean"),
    ("wind, action-uniform 0.1", "action-uniform", 0.1, "mean"),
    ("observation one step late, delay 1", "delay", 1.0, "mean"),
    ("observation two steps late, delay 2", "delay", 2.0, "mean"),
    ("lost observations, dropout 0.2", "dropout", 0.2, "mean"),
    ("model mismatch, environment-uniform r 0.1, mean", "environment-uniform", 0.1, "mean"),
    ("model mismatch, environment-uniform r 0.2, mean", "environment-uniform", 0.2, "mean"),
    ("model mismatch, environment-worst r 0.1 (every vertex)", "environment-worst", 0.1, "worst"),
    ("one drone stops halfway, failure 0.5, worst agent", "failure", 0.5, "worst"),
    ("one drone stops at 30 %, failure 0.3, worst agent", "failure", 0.3, "worst"),
)
VARIANTS = {"plain": "", "smooth": "-smooth", "robust": "-robust"}


def condition_figures(report: dict[str, Any], statistic: str) -> dict[str, Any]:
    cond = report["conditions"][1]
    worst = cond.get("worst_case") or {}
    ect = worst.get("ect", cond["ect"]["max"]) if statistic == "worst" else cond["ect"]["mean"]
    return {"ect": ect, "completion_rate": cond["completion_rate"], "worst_case": cond.get("worst_case")}


def measure(preset: str, path: Path, episodes: int) -> dict[str, Any]:
    scenario = load_scenario(f"preset:{preset}")
    bundle = load_bundle(path)
    nominal = evaluate(scenario, bundle, episodes=1)["conditions"][0]
    out: dict[str, Any] = {"nominal": nominal["ect"]["mean"], "conditions": {}}
    for label, attack, eps, statistic in ROWS:
        started = time.perf_counter()
        report = evaluate(scenario, bundle, attacks=[attack], epsilons=[eps], episodes=episodes, seed=0)
        figures = condition_figures(report, statistic)
        figures["wall_s"] = time.perf_counter() - started
        out["conditions"][label] = figures
    return out


def checks(robust: dict[str, Any], plain: dict[str, Any], smooth: dict[str, Any]) -> list[tuple[str, str, bool]]:
    """Issue 22's required figures on one robust policy: (what, measured, met)."""
    nom, c = robust["nominal"], robust["conditions"]

    def ratio(label: str) -> float:
        return c[label]["ect"] / nom

    env_u = c["model mismatch, environment-uniform r 0.2, mean"]
    rows = [
        ("nominal <= 1.05 x plain", f"{nom / plain['nominal']:.3f} x", nom <= 1.05 * plain["nominal"]),
        (
            "environment-worst r 0.1 <= 1.5 x nominal",
            f"{ratio('model mismatch, environment-worst r 0.1 (every vertex)'):.2f} x",
            ratio("model mismatch, environment-worst r 0.1 (every vertex)") <= 1.5,
        ),
        (
            "environment-uniform r 0.2 mean <= 1.5 x nominal, 100 % complete",
            f"{env_u['ect'] / nom:.2f} x, {env_u['completion_rate']:.0%}",
            env_u["ect"] / nom <= 1.5 and env_u["completion_rate"] == 1.0,
        ),
        (
            "failure 0.5 worst agent <= 2.5 x nominal",
            f"{ratio('one drone stops halfway, failure 0.5, worst agent'):.2f} x",
            ratio("one drone stops halfway, failure 0.5, worst agent") <= 2.5,
        ),
        (
            "delay 1 <= 1.15 x nominal",
            f"{ratio('observation one step late, delay 1'):.3f} x",
            ratio("observation one step late, delay 1") <= 1.15,
        ),
    ]
    for label in ("observation noise, uniform eps 0.05", "largest action change, pgd eps 0.05"):
        ours, theirs = c[label]["ect"], smooth["conditions"][label]["ect"]
        rows.append((f"{label}: no worse than smooth", f"{ours:.3f} vs {theirs:.3f}", ours <= theirs + 1e-9))
    return rows


def markdown(results: dict[str, dict[str, Any]]) -> str:
    lines: list[str] = []
    for preset, by_variant in results.items():
        variants = list(by_variant)
        lines += [f"### {preset}", "", "| disruption | " + " | ".join(variants) + " |"]
        lines.append("|---|" + "---|" * len(variants))
        lines.append("| nominal ECT | " + " | ".join(f"{by_variant[v]['nominal']:.3f}" for v in variants) + " |")
        for label, *_ in ROWS:
            cells = []
            for v in variants:
                f = by_variant[v]["conditions"][label]
                done = "" if f["completion_rate"] == 1.0 else f", {f['completion_rate']:.0%} complete"
                cells.append(f"{f['ect']:.2f} ({f['ect'] / by_variant[v]['nominal']:.2f}x{done})")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
        if {"plain", "smooth", "robust"} <= set(by_variant):
            lines += ["| required (robust policy) | measured | met |", "|---|---|---|"]
            for what, measured, met in checks(by_variant["robust"], by_variant["plain"], by_variant["smooth"]):
                lines.append(f"| {what} | {measured} | {'yes' if met else '**no**'} |")
            lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, help="output folder (default: a new temporary one)")
    p.add_argument("--presets", nargs="+", default=["paper-4-targets", "paper-5-targets"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument(
        "--policies", type=Path, default=ROOT / "policies", help="folder of NAME[-smooth|-robust].safetensors"
    )
    p.add_argument("--episodes", type=int, default=100, help="episodes of the random conditions (default 100)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = args.out or Path(tempfile.mkdtemp(prefix="robust_policies_"))
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    for preset in args.presets:
        results[preset] = {}
        for variant in args.variants:
            path = args.policies / f"{preset}{VARIANTS[variant]}.safetensors"
            results[preset][variant] = measure(preset, path, args.episodes)
            print(f"{preset} {variant}: done", file=sys.stderr, flush=True)
    (out / "robust_policies.json").write_text(json.dumps(results, indent=1, default=str))
    table = markdown(results)
    (out / "robust_policies.md").write_text(table)
    print(table)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
