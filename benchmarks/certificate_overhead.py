"""Speed of the Table II protocol (nominal, uniform and learned at 0.025 and 0.05, 100
episodes) on one shipped policy, and the share of it the certificates take.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/certificate_overhead.py [--policy policies/paper-4-targets.safetensors]

Prints wall and CPU (process) seconds of the whole protocol and of the certificates inside it
(timed by wrapping `certify_action_shift`), per condition. CPU time is what one core spends,
which is what the speed budget is about when the machine is shared.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import harvest_core.evaluate as evaluate_module
from harvest_core.bundle import load_bundle
from harvest_core.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="preset:paper-4-targets")
    p.add_argument("--policy", default="policies/paper-4-targets.safetensors")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # import torch._dynamo before timing
    scenario, bundle = load_scenario(args.scenario), load_bundle(ROOT / args.policy)
    original = evaluate_module.certify_action_shift
    spent = {"wall": 0.0, "cpu": 0.0, "calls": 0}

    def timed(*a, **k):
        w, c = time.perf_counter(), time.process_time()
        try:
            return original(*a, **k)
        finally:
            spent["wall"] += time.perf_counter() - w
            spent["cpu"] += time.process_time() - c
            spent["calls"] += 1

    # The cheapest condition (uniform at 0.05): its CPU time with the certificate and with a
    # trivial one (epsilon 0 returns zeros at once), min of 5, nominal-only run subtracted.
    for label, fn in (("with certificate", original), ("without", lambda net, states, eps, rho_max: original(net, states, 0.0, rho_max))):
        evaluate_module.certify_action_shift = fn
        costs = []
        for _ in range(5):
            c = time.process_time()
            evaluate_module.evaluate(scenario, bundle, episodes=100)
            nominal = time.process_time() - c
            c = time.process_time()
            evaluate_module.evaluate(scenario, bundle, attacks=["uniform"], epsilons=[0.05], episodes=100)
            costs.append(time.process_time() - c - nominal)
        print(f"uniform 0.05 condition, {label}: {min(costs) * 1000:.1f} ms CPU (min of 5)", flush=True)
    evaluate_module.certify_action_shift = timed
    for _ in range(args.repeats):
        spent.update(wall=0.0, cpu=0.0, calls=0)
        w, c = time.perf_counter(), time.process_time()
        evaluate_module.evaluate(scenario, bundle, attacks=["uniform", "learned"], epsilons=[0.025, 0.05], episodes=100)
        wall, cpu = time.perf_counter() - w, time.process_time() - c
        print(f"Table II protocol: {wall:.2f} s wall, {cpu:.2f} s CPU; certificates: {spent['calls']} calls, {spent['wall']:.3f} s wall, "
              f"{spent['cpu']:.3f} s CPU ({spent['cpu'] / cpu:.1%} of the CPU; {spent['cpu'] / spent['calls'] * 1000:.1f} ms CPU per condition)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
