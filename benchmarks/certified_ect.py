"""Certified worst-case ECT (docs/certified.md): tightness and speed on the four shipped policies.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/certified_ect.py --out /tmp/certified

For each policy and epsilon: the certified bound (`verify.reachability.certify_ect`, components
"all") and its CPU time (this process, one torch thread); the strongest attack found, the worst
episode over `pgd` (10 episodes, SPEC defaults) and `optimal` (its defaults: the strongest
attack of the list), from one `evaluate`; then the brackets and the certified completion radius
(bisection on [0, 0.05] to 0.0005) as `evaluate --certify-ect` computes them
(`evaluation.certified.certified_ect`), with each bound computed once. The table's width is
certified / attack - 1. Writes certified_ect.json and certified_ect.md into --out.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from harvest_core.evaluation.certified import certified_ect
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.evaluation.report import Report
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.scenario import load_scenario
from harvest_core.verify.reachability import certify_ect

ROOT = Path(__file__).resolve().parent.parent
POLICIES = [
    ("preset:paper-4-targets", "policies/paper-4-targets.safetensors"),
    ("preset:paper-4-targets", "policies/paper-4-targets-smooth.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets-smooth.safetensors"),
]
EPSILONS = [0.001, 0.0025, 0.005, 0.01, 0.025]


def measure(scenario_ref: str, policy: str, epsilons: list[float], attacks: list[str], episodes: int) -> dict:
    scenario = load_scenario(scenario_ref)
    bundle = load_bundle(str(ROOT / policy))  # an absolute path stays itself
    network = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)  # as evaluate runs it
    network.requires_grad_(False)
    rows, bounds = [], {}

    def bound(eps: float, components: str) -> tuple[float | None, str | None]:
        # Each bound once, timed: the table's rows, then the radius's probes reuse them.
        if (eps, components) not in bounds:
            start = time.process_time()
            found = certify_ect(scenario, network, eps, components)
            bounds[eps, components] = (found.bound, found.reason)
            rows.append(
                {
                    "epsilon": eps,
                    "certified": found.bound,
                    "reason": found.reason,
                    "pieces": found.pieces,
                    "proved_step": found.proved_step,
                    "blowup_step": found.blowup_step,
                    "position_width": found.position_width,
                    "cpu_seconds": time.process_time() - start,
                }
            )
        return bounds[eps, components]

    start = time.process_time()
    report = Report.model_validate(evaluate(scenario, bundle, attacks=attacks, epsilons=epsilons, episodes=episodes))
    attack_seconds = time.process_time() - start
    # What `evaluate --certify-ect` adds, with the bounds above (the same function, cached).
    summary = certified_ect(report.conditions, {}, bound)
    brackets = {b.epsilon: b for b in summary.worst_case_bracket}
    table_rows = [r for r in rows if r["epsilon"] in brackets]
    for row in table_rows:
        b = brackets[row["epsilon"]]
        row["attack"], row["attack_ect"] = b.attack, b.bracket[0]
        if row["certified"] is not None:
            assert row["attack_ect"] <= row["certified"], (policy, row)
    return {
        "policy": policy,
        "scenario": scenario_ref,
        "nominal_ect": report.conditions[0].ect.mean,
        "nominal_certified": report.conditions[0].certified_ect_max,
        "certified_completion_radius": summary.certified_completion_radius,
        "radius_bracket": summary.radius_bracket,
        "radius_probes": [p.model_dump() for p in summary.radius_probes],
        "attack_cpu_seconds": attack_seconds,
        "rows": sorted(table_rows, key=lambda r: r["epsilon"]),
    }


def table(results: list[dict]) -> str:
    lines = [
        "| policy | eps | certified | strongest attack (which) | width | CPU s | pieces |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        name = Path(r["policy"]).stem
        for row in r["rows"]:
            cert = row["certified"]
            width = "" if cert is None else f"{cert / row['attack_ect'] - 1:+.2%}"
            shown = f"{cert:.3f}" if cert is not None else f"null (set blew up at step {row['blowup_step']})"
            lines.append(
                f"| {name} | {row['epsilon']:g} | {shown} | {row['attack_ect']:.3f} ({row['attack']}) | {width} | "
                f"{row['cpu_seconds']:.1f} | {row['pieces']} |"
            )
    lines += ["", "| policy | nominal ECT | certified at eps 0 | certified_completion_radius [proved, not] |"]
    lines.append("|---|---|---|---|")
    for r in results:
        lo, hi = r["radius_bracket"]
        lines.append(
            f"| {Path(r['policy']).stem} | {r['nominal_ect']:.4f} | {r['nominal_certified']:.4f} | "
            f"{r['certified_completion_radius']:.4g} [{lo:.4g}, {hi if hi is None else f'{hi:.4g}'}] |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None, help="folder for the JSON and table (default: a temp dir)")
    parser.add_argument("--epsilon", type=float, nargs="+", default=EPSILONS)
    parser.add_argument("--attack", nargs="+", default=["pgd", "optimal"])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--policy", nargs="*", default=None, help="policy files (default: the four shipped ones)")
    parser.add_argument("--scenario", default=None, help="the scenario of every --policy (default: their presets)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = args.out or Path(tempfile.mkdtemp(prefix="certified-ect-"))
    out.mkdir(parents=True, exist_ok=True)
    if args.scenario is not None:
        chosen = [(args.scenario, p) for p in args.policy or []]
    else:
        chosen = [p for p in POLICIES if args.policy is None or p[1] in args.policy]
    results = [measure(s, p, args.epsilon, args.attack, args.episodes) for s, p in chosen]
    (out / "certified_ect.json").write_text(json.dumps(results, indent=1))
    text = table(results)
    (out / "certified_ect.md").write_text(text + "\n")
    print(text)
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
