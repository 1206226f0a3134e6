"""Attack ranking (docs/attacks.md): damage of every attack on the four shipped policies at
two epsilons, its cost in seconds, and the certified action-shift bound beside the worst
shift measured.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/attack_ranking.py --out /tmp/ranking.json

For each policy: one `evaluate` per attack with both epsilons (100 episodes), timed (wall
and this process's CPU time; the table shows CPU, which a loaded shared machine inflates far
less than wall time); the nominal-only evaluation is timed too and subtracted, so the
seconds are the attack's own cost for its two conditions. The certificate's own time (it is
inside every condition) is timed separately on the nominal trajectory. "pgd-50 on nominal"
is a strong pgd (50 steps of 0.05 eps) run on the nominal trajectory's states, the states
the certificate is about. Also times the Table II protocol (nominal, uniform and learned at
both epsilons, 100 episodes). One torch thread, like the CLI and the workers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from harvest_core.attacks import ATTACKS, AttackContext
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import PolicyNetwork, displacement
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.scenario import load_scenario
from harvest_core.verify.certify import certify_action_shift

ROOT = Path(__file__).resolve().parent.parent
POLICIES = [
    ("preset:paper-4-targets", "policies/paper-4-targets.safetensors"),
    ("preset:paper-4-targets", "policies/paper-4-targets-smooth.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets.safetensors"),
    ("preset:paper-5-targets", "policies/paper-5-targets-smooth.safetensors"),
]


def _nominal_states(report: dict) -> torch.Tensor:
    traj = report["conditions"][0]["sample_trajectory"]
    rows = [
        [*(c for p in pos for c in p), *col]
        for pos, col in zip(traj["positions"][:-1], traj["collected"][:-1], strict=True)
    ]
    return torch.tensor(rows, dtype=torch.float64)


def _pgd_on_nominal(network: PolicyNetwork, scenario, states: torch.Tensor, eps: float) -> float:
    attack = ATTACKS["pgd"]
    generator = torch.Generator().manual_seed(0)
    pert = attack.build(
        AttackContext(network, BatchedEnv(scenario, 1), eps, generator), attack.settings_model(steps=50, step_size=0.05)
    )
    head = network.manifest.action_head
    with torch.no_grad():
        clean = displacement(network.mean_output(states), head, scenario.rho_max)
        taken = displacement(network.mean_output(pert.perturb(states, generator)), head, scenario.rho_max)
    return float(torch.linalg.vector_norm(taken - clean, dim=-1).max())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--attacks", nargs="+", default=["uniform", "learned", "pgd", "critic", "optimal"])
    p.add_argument("--epsilons", nargs="+", type=float, default=[0.025, 0.05])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument(
        "--policies", nargs="+", type=int, default=list(range(len(POLICIES))), help="indices into the shipped list"
    )
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    # The first Adam of a process imports torch._dynamo (seconds, once per process): pay it
    # before timing, so that the figures are the attacks' own cost.
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    # A process's first evaluation also pays one-time costs (the compiled kernels loaded from
    # numba's cache, lazy imports, the allocator's first buffers): seconds that would land in the
    # nominal time subtracted below and make cheap attacks' seconds negative. Pay them untimed.
    scenario_ref, path = POLICIES[args.policies[0]]
    evaluate(
        load_scenario(scenario_ref), load_bundle(ROOT / path), attacks=["uniform", "pgd"], epsilons=[0.05], episodes=2
    )
    rows, timings = [], []
    for index in args.policies:
        scenario_ref, path = POLICIES[index]
        scenario, bundle = load_scenario(scenario_ref), load_bundle(ROOT / path)
        network = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)
        network.requires_grad_(False)
        # The nominal-only cost, subtracted from each attack's evaluation (which runs it too): the
        # least of three runs, as a single run's noise would be subtracted from every attack.
        t_nominal = c_nominal = float("inf")
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            nominal = evaluate(scenario, bundle, episodes=args.episodes)
            t_nominal, c_nominal = min(t_nominal, time.perf_counter() - t0), min(c_nominal, time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        evaluate(scenario, bundle, attacks=["uniform", "learned"], epsilons=args.epsilons, episodes=args.episodes)
        t_table2, c_table2 = time.perf_counter() - t0, time.process_time() - c0
        states = _nominal_states(nominal)
        cert_s = {}
        for eps in args.epsilons:
            t0 = time.perf_counter()
            certify_action_shift(network, states, eps, scenario.rho_max)
            cert_s[eps] = time.perf_counter() - t0
        timings.append(
            {
                "policy": Path(path).stem,
                "nominal_s": t_nominal,
                "table2_protocol_s": t_table2,
                "table2_protocol_cpu_s": c_table2,
                "certificate_s": cert_s,
            }
        )
        print(
            f"{Path(path).stem}: nominal {t_nominal:.2f} s, Table II protocol {t_table2:.2f} s wall, "
            f"{c_table2:.2f} s CPU, certificate {', '.join(f'{v * 1000:.1f} ms' for v in cert_s.values())}",
            flush=True,
        )
        pgd_nominal = {eps: _pgd_on_nominal(network, scenario, states, eps) for eps in args.epsilons}
        for attack in args.attacks:
            t0, c0 = time.perf_counter(), time.process_time()
            report = evaluate(scenario, bundle, attacks=[attack], epsilons=args.epsilons, episodes=args.episodes)
            seconds, cpu = time.perf_counter() - t0 - t_nominal, time.process_time() - c0 - c_nominal
            for c in report["conditions"][1:]:
                row = {
                    "policy": Path(path).stem,
                    "attack": attack,
                    "epsilon": c["epsilon"],
                    "ect_mean": c["ect"]["mean"],
                    "ect_std": c["ect"]["std"],
                    "degradation": c["degradation"],
                    "completion_rate": c["completion_rate"],
                    "seconds_both_eps": seconds,
                    "cpu_s_both_eps": cpu,
                    "action_shift_max": c["action_shift_max"],
                    "certified": c["certified_action_shift_max"],
                    "certified_ibp": c["certified_action_shift_ibp_max"],
                    "pgd50_on_nominal": pgd_nominal[c["epsilon"]],
                    "nominal_ect": report["conditions"][0]["ect"]["mean"],
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
    print(
        "\n| policy | ε | attack | ECT mean ± std | degradation | CPU s (both ε) | worst shift (attacked run) "
        "| certified (CROWN / IBP) | pgd-50 on nominal |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: (r["policy"], r["epsilon"], -r["ect_mean"])):
        print(
            f"| {r['policy']} | {r['epsilon']:g} | {r['attack']} | {r['ect_mean']:.3f} ± {r['ect_std']:.3f} | "
            f"{r['degradation']:+.2%} | {r['cpu_s_both_eps']:.1f} | "
            f"{r['action_shift_max']:.3f} | {r['certified']:.3f} / {r['certified_ibp']:.2f} | "
            f"{r['pgd50_on_nominal']:.3f} |"
        )
    if args.out is not None:
        args.out.write_text(json.dumps({"rows": rows, "timings": timings}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
