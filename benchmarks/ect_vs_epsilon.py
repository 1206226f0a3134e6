"""Mean ECT against epsilon (0 to 0.1) per attack, for the shipped plain and smooth policies:
the figure of docs/results.md.

    .venv/bin/python benchmarks/ect_vs_epsilon.py --out docs/ect_vs_epsilon.json \
        --figure docs/ect_vs_epsilon.png

One `harvest_core.evaluation.evaluate.evaluate` per policy (and one more for positive uniform noise,
`uniform+`), 100 episodes per condition, the 95% interval of the mean as a band.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = [
    ("preset:paper-4-targets", "policies/paper-4-targets.safetensors"),
    ("preset:paper-4-targets", "policies/paper-4-targets-smooth.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets-smooth.safetensors"),
]
EPSILONS = [0.0125 * i for i in range(1, 9)]


def curves(
    scenario_ref: str, bundle_path: str, attacks: list[str], epsilons: list[float], episodes: int, seed: int
) -> list[dict[str, Any]]:
    scenario, bundle = load_scenario(scenario_ref), load_bundle(ROOT / bundle_path)
    common = {"epsilons": epsilons, "episodes": episodes, "seed": seed}
    report = evaluate(scenario, bundle, attacks=[a for a in attacks if a != "uniform+"], **common)
    conditions = report["conditions"]
    if "uniform+" in attacks:
        positive = evaluate(
            scenario, bundle, attacks=["uniform"], attack_settings={"uniform": {"support": "positive"}}, **common
        )
        conditions += [{**c, "attack": "uniform+"} for c in positive["conditions"][1:]]
    keep = ("attack", "epsilon", "ect", "completion_rate", "degradation", "action_shift_mean")
    return [{k: c[k] for k in keep} for c in conditions]


def figure(path: Path, results: dict[str, list[dict[str, Any]]], attacks: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.8), sharey=False, squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        conds = results[name]
        nominal = conds[0]
        for attack in attacks:
            pts = [nominal] + sorted((c for c in conds if c["attack"] == attack), key=lambda c: c["epsilon"])
            xs = [c["epsilon"] for c in pts]
            ax.plot(xs, [c["ect"]["mean"] for c in pts], "o-", ms=3, label=attack)
            ax.fill_between(xs, [c["ect"]["ci95"][0] for c in pts], [c["ect"]["ci95"][1] for c in pts], alpha=0.2)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("epsilon")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean ECT (95% interval)")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--policy", nargs=2, action="append", metavar=("SCENARIO", "BUNDLE"), help="default: the four shipped policies"
    )
    p.add_argument("--attacks", nargs="+", default=["uniform", "uniform+", "learned", "pgd"])
    p.add_argument("--epsilons", nargs="+", type=float, default=EPSILONS)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--figure", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    results: dict[str, list[dict[str, Any]]] = {}
    for scenario_ref, bundle_path in args.policy or SHIPPED:
        t0 = time.perf_counter()
        results[Path(bundle_path).stem] = curves(
            scenario_ref, bundle_path, args.attacks, args.epsilons, args.episodes, args.seed
        )
        print(f"{bundle_path}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    print("| policy | attack | " + " | ".join(f"{e:g}" for e in args.epsilons) + " |")
    print("|---|---|" + "---|" * len(args.epsilons))
    for name, conds in results.items():
        for attack in args.attacks:
            row = {c["epsilon"]: c["ect"]["mean"] for c in conds if c["attack"] == attack}
            print(f"| {name} | {attack} | " + " | ".join(f"{row[e]:.2f}" for e in args.epsilons) + " |")
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1))
    if args.figure is not None:
        figure(args.figure, results, args.attacks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
