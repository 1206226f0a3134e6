"""Table II of the paper: smooth vs non-smooth policies under uniform, learned (SR²L
adversary) and pgd observation attacks at several epsilons, 100 episodes each.

    .venv/bin/python benchmarks/table2_robustness.py --out docs/table2.json

Uses the project's evaluator (`harvest_core.evaluate.evaluate`, the same as `harvest
evaluate`) on the shipped policies and prints a Markdown table of mean ± std ECT (ddof 1),
completion rate and degradation against the nominal condition.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from harvest_core.bundle import load_bundle
from harvest_core.evaluate import evaluate
from harvest_core.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_POLICIES = [
    ("preset:paper-4-targets", "policies/paper-4-targets.safetensors"),
    ("preset:paper-4-targets", "policies/paper-4-targets-smooth.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets-smooth.safetensors"),
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", nargs=2, action="append", metavar=("SCENARIO", "BUNDLE"), help="default: the four shipped policies")
    p.add_argument("--attacks", nargs="+", default=["uniform", "learned", "pgd"])
    p.add_argument("--epsilons", nargs="+", type=float, default=[0.025, 0.05])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write every report as JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    reports = []
    print("| policy | attack | epsilon | ECT (mean ± std) | completed | degradation |\n|---|---|---|---|---|---|")
    for scenario_ref, bundle_path in args.policy or DEFAULT_POLICIES:
        path = Path(bundle_path) if Path(bundle_path).is_absolute() else ROOT / bundle_path
        t0 = time.perf_counter()
        report = evaluate(load_scenario(scenario_ref), load_bundle(path), attacks=args.attacks, epsilons=args.epsilons, episodes=args.episodes, seed=args.seed)
        print(f"{path.name}: evaluated in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        reports.append({"scenario": scenario_ref, "policy": str(bundle_path), "report": report})
        for c in report["conditions"]:
            e = c["ect"]
            print(f"| {path.stem} | {c['attack']} | {c['epsilon']:g} | {e['mean']:.2f} ± {e['std']:.2f} | {c['completion_rate']:.0%} | {c['degradation']:+.1%} |", flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(reports, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
