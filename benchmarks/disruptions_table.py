"""Every disruption of SPEC §6b at two strengths on the four shipped policies (docs/disruptions.md).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/disruptions_table.py --episodes 30 --out /tmp/disruptions

For each shipped policy: one `evaluate` with the nominal condition, observation noise
(`uniform` at 0.05, the attack harvest measured before v3) and every disruption at its
strengths (`attack_epsilons`), judged by one gate (--gate, default max_degradation 0.25 on the
upper 95 % bound). Writes `disruptions.json` (the four reports), `disruptions.md` (the table:
mean ECT and degradation per condition, the gate's verdict per policy) and `disruptions.png`
(degradation per condition and policy) into --out. One torch thread, like the CLI and the workers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
POLICIES = [
    ("paper-4 plain", "preset:paper-4-targets", "policies/paper-4-targets.safetensors"),
    ("paper-4 smooth", "preset:paper-4-targets", "policies/paper-4-targets-smooth.safetensors"),
    ("paper-5 plain", "preset:paper-5-targets", "policies/paper-5-targets.safetensors"),
    ("paper-5 smooth", "preset:paper-5-targets", "policies/paper-5-targets-smooth.safetensors"),
]
STRENGTHS: dict[str, list[float]] = {
    "uniform": [0.05],
    "action-uniform": [0.05, 0.1],
    "action-optimal": [0.05, 0.1],
    "delay": [1, 2],
    "dropout": [0.2, 0.5],
    "environment-uniform": [0.1, 0.2],
    "environment-worst": [0.05, 0.1],
    "failure": [0.5, 0.75],
}


def run(episodes: int, gate: dict, policies: list[tuple[str, str, str]]) -> list[dict]:
    rows = []
    for label, scenario_ref, path in policies:
        start, cpu = time.perf_counter(), time.process_time()
        report = evaluate(
            load_scenario(scenario_ref),
            load_bundle(ROOT / path),
            attacks=list(STRENGTHS),
            attack_epsilons=STRENGTHS,
            episodes=episodes,
            seed=0,
            gate=gate,
        )
        rows.append(
            {
                "policy": label,
                "scenario": scenario_ref,
                "file": path,
                "wall_s": time.perf_counter() - start,
                "cpu_s": time.process_time() - cpu,
                "report": report,
            }
        )
        print(f"{label}: {rows[-1]['cpu_s']:.1f} s CPU, gate {'passed' if report['gate']['passed'] else 'FAILED'}")
    return rows


def markdown(rows: list[dict], gate: dict, episodes: int) -> str:
    conditions = [(c["attack"], c["epsilon"]) for c in rows[0]["report"]["conditions"]]
    head = "| condition | " + " | ".join(r["policy"] for r in rows) + " |"
    lines = [head, "|---" * (len(rows) + 1) + "|"]
    for attack, eps in conditions:
        cells = []
        for r in rows:
            c = next(x for x in r["report"]["conditions"] if (x["attack"], x["epsilon"]) == (attack, eps))
            failed = [k for k in r["report"]["gate"]["checks"] if (k["attack"], k["epsilon"]) == (attack, eps)]
            mark = " **FAIL**" if any(not k["passed"] for k in failed) else ""
            done = "" if c["completion_rate"] == 1 else f", {c['completion_rate']:.0%} done"
            cells.append(f"{c['ect']['mean']:.2f} ({c['degradation']:+.0%}{done}){mark}")
        name = "nominal" if attack == "none" else f"{attack} {eps:g}"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    verdicts = " | ".join("passes" if r["report"]["gate"]["passed"] else "fails" for r in rows)
    lines.append(f"| gate {json.dumps(gate)} | {verdicts} |")
    lines.append("")
    lines.append(f"Mean ECT (degradation against nominal); {episodes} episodes per random condition, seed 0.")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = [(c["attack"], c["epsilon"]) for c in rows[0]["report"]["conditions"][1:]]
    fig, ax = plt.subplots(figsize=(9, 0.6 + 0.45 * len(conditions)))
    height = 0.8 / len(rows)
    for i, r in enumerate(rows):
        found = {(c["attack"], c["epsilon"]): c for c in r["report"]["conditions"]}
        ys = [k + (i - (len(rows) - 1) / 2) * height for k in range(len(conditions))]
        ax.barh(ys, [100 * found[key]["degradation"] for key in conditions], height, label=r["policy"])
    ax.set_yticks(range(len(conditions)), [f"{a} {e:g}" for a, e in conditions])
    ax.invert_yaxis()
    ax.set_xscale("symlog", linthresh=10)
    ax.set(xlabel="degradation of mean ECT (%, symlog)", title="Disruptions on the shipped policies")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(out / "disruptions.png", dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--gate", default='{"max_degradation": 0.25}')
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--only", nargs="*", help="policy labels to run (default: all four)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    gate = json.loads(args.gate)
    policies = [p for p in POLICIES if not args.only or p[0] in args.only]
    rows = run(args.episodes, gate, policies)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "disruptions.json").write_text(json.dumps(rows, indent=1) + "\n")
    table = markdown(rows, gate, args.episodes)
    (args.out / "disruptions.md").write_text(table)
    figure(rows, args.out)
    print(table)


if __name__ == "__main__":
    main()
