"""Figures of docs/baselines.md, "The proved bound": on both presets and on generated families,
the simple bound, the proved bound (`harvest bound`), the best plan (`harvest plan`, seed 0)
and the shipped policies' nominal ECT, with CPU seconds, and the ratio proved bound / best plan.

    python benchmarks/proved_bound.py --out /tmp/bound-figures            # presets and families
    python benchmarks/proved_bound.py --presets-only --bound-time-limit 600 --out /tmp/b
    python benchmarks/proved_bound.py --scenario my.json --out /tmp/b

Every certificate is re-checked (`verify_certificate`) and every ECT is the exact simulator's.
A shipped policy is run wherever its sizes fit the scenario (the paper-5 policies fit 3-agent,
5-target families: a transfer, labelled so). Writes OUT/results.json and OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.planning.optimize import plan
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import load_scenario, parse_scenario
from harvest_core.sim.scenario_families import family_scenario
from harvest_core.verify.bound_certificate import verify_certificate
from harvest_core.verify.lower_bound import proved_lower_bound

POLICIES = ("paper-4-targets", "paper-4-targets-smooth", "paper-5-targets", "paper-5-targets-smooth")
FAMILIES = (("uniform", 0), ("clustered", 0), ("grid", 0), ("corridor", 0))


def shipped_ects(scenario: Any, policies_dir: Path) -> dict[str, float]:
    """Nominal ECT of every shipped policy whose sizes fit (deterministic: one episode)."""
    out = {}
    for name in POLICIES:
        bundle = load_bundle(str(policies_dir / f"{name}.safetensors"))
        try:
            bundle.check_scenario(scenario)
        except Exception:  # noqa: BLE001 - another size: not applicable
            continue
        report = evaluate(scenario, bundle, episodes=1, seed=0)
        out[name] = report["conditions"][0]["ect"]["mean"]
    return out


def measure(scenario: Any, args: argparse.Namespace, say: Any) -> dict[str, Any]:
    cpu = time.process_time()
    found = plan(scenario, seed=0, time_limit=args.plan_time_limit)
    plan_cpu = time.process_time() - cpu
    cpu = time.process_time()
    bound = proved_lower_bound(scenario, time_limit=args.bound_time_limit, upper=found.ect, progress=say)
    bound_cpu = time.process_time() - cpu
    if bound.certificate is not None:
        verify_certificate(scenario, bound.certificate)
    last = [a for a in bound.attempts if not a["proved"]]
    return {
        "scenario": scenario.name,
        "simple_lower_bound": bound.simple_lower_bound,
        "proved_lower_bound": bound.lower_bound,
        "best_plan": found.ect,
        "ratio": bound.lower_bound / found.ect,
        "plan_cpu_s": round(plan_cpu, 1),
        "bound_cpu_s": round(bound_cpu, 1),
        "bound_stopped_by_time_limit": bound.stopped_by_time_limit,
        "finest_cell": min((a["cell"] for a in bound.attempts), default=None),
        "first_unproved": last[-1] if last else None,
        "shipped": shipped_ects(scenario, Path(args.policies)),
    }


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| scenario | simple bound | proved bound | best plan | proved / best | bound CPU s | plan CPU s "
        "| shipped policies |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        shipped = ", ".join(f"{k} {v:.3f}" for k, v in r["shipped"].items()) or "-"
        lines.append(
            f"| {r['scenario']} | {r['simple_lower_bound']:.3f} | {r['proved_lower_bound']:.3f} | {r['best_plan']:.3f} "
            f"| {r['ratio']:.3f} | {r['bound_cpu_s']} | {r['plan_cpu_s']} | {shipped} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="folder for results.json and table.md")
    parser.add_argument("--presets-only", action="store_true")
    parser.add_argument("--families-only", action="store_true")
    parser.add_argument("--scenario", action="append", help="these scenarios instead (file or preset:NAME)")
    parser.add_argument("--plan-time-limit", type=float, default=60.0)
    parser.add_argument("--bound-time-limit", type=float, default=600.0)
    parser.add_argument("--policies", default="policies")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    say = (lambda message: None) if args.quiet else (lambda message: print(message, flush=True))
    scenarios = [load_scenario("preset:paper-4-targets"), load_scenario("preset:paper-5-targets")]
    if args.scenario:
        scenarios = [load_scenario(ref) for ref in args.scenario]
    elif args.families_only:
        scenarios = [parse_scenario(family_scenario(3, 5, layout, seed)) for layout, seed in FAMILIES]
    elif not args.presets_only:
        scenarios += [parse_scenario(family_scenario(3, 5, layout, seed)) for layout, seed in FAMILIES]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for scenario in scenarios:
        rows.append(measure(scenario, args, say))
        say(json.dumps(rows[-1]))
        (out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    (out / "table.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
