"""Speed of the Table II protocol (nominal, uniform and learned at 0.025 and 0.05, 100
episodes) on one shipped policy, and the share of a condition's time the certificate takes.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/certificate_overhead.py \\
        [--policy policies/paper-4-targets.safetensors] [--rounds 15]

The condition measured is the cheapest one, uniform at 0.05 (100 episodes), where the
certificate's share is largest (a trained or iterative attack costs 10-300 times more). In
each of `rounds` rounds, in turn: a nominal-only evaluation, uniform at 0.05 with the
certificate, and the same with a trivial certificate (epsilon 0 returns zeros at once). The
condition's time is that evaluation minus the round's nominal-only one (CPU time of this
process, so other processes on a shared machine count less). Two figures of the share:

- direct: the certificate's own CPU time (timed around `certify_action_shift` inside the
  condition) over the condition's time without it; little noise, as the numerator is timed
  exactly;
- paired difference: (with - without) over without, round by round; the honest end-to-end
  figure, but a difference of two noisy timings.

Both are printed as the median with the min-max over the rounds. Then the Table II protocol,
`repeats` times, with the certificates' share of its CPU.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

import harvest_core.evaluation.evaluate as evaluate_module
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


def _spread(values: list[float], scale: float = 1.0, fmt: str = ".1f") -> str:
    v = [x * scale for x in values]
    return f"{statistics.median(v):{fmt}} (min {min(v):{fmt}}, max {max(v):{fmt}})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="preset:paper-4-targets")
    p.add_argument("--policy", default="policies/paper-4-targets.safetensors")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # import torch._dynamo before timing
    scenario, bundle = load_scenario(args.scenario), load_bundle(ROOT / args.policy)
    original = evaluate_module.certify_action_shift
    spent = {"cpu": 0.0, "calls": 0}

    def timed(*a, **k):
        c = time.process_time()
        try:
            return original(*a, **k)
        finally:
            spent["cpu"] += time.process_time() - c
            spent["calls"] += 1

    def trivial(net, states, eps, rho_max):
        return original(net, states, 0.0, rho_max)

    def cpu_of(**kwargs) -> float:
        c = time.process_time()
        evaluate_module.evaluate(scenario, bundle, episodes=100, **kwargs)
        return time.process_time() - c

    cpu_of(attacks=["uniform"], epsilons=[0.05])  # warm-up (first-call caches)
    without, direct, paired, cert = [], [], [], []
    try:
        for _ in range(args.rounds):
            evaluate_module.certify_action_shift = original
            nominal = cpu_of()
            evaluate_module.certify_action_shift = timed
            spent.update(cpu=0.0, calls=0)
            with_cert = cpu_of(attacks=["uniform"], epsilons=[0.05]) - nominal
            evaluate_module.certify_action_shift = trivial
            no_cert = cpu_of(attacks=["uniform"], epsilons=[0.05]) - nominal
            without.append(no_cert)
            cert.append(spent["cpu"])
            direct.append(spent["cpu"] / no_cert)
            paired.append((with_cert - no_cert) / no_cert)
    finally:
        evaluate_module.certify_action_shift = original
    print(
        f"uniform 0.05 condition ({args.rounds} rounds): {_spread(without, 1000)} ms CPU without the certificate; "
        f"certificate {_spread(cert, 1000, '.2f')} ms CPU",
        flush=True,
    )
    print(
        f"certificate's share of the condition: direct {_spread(direct, 100)} %, paired difference "
        f"{_spread(paired, 100)} %",
        flush=True,
    )

    evaluate_module.certify_action_shift = timed
    try:
        for _ in range(args.repeats):
            spent.update(cpu=0.0, calls=0)
            w, c = time.perf_counter(), time.process_time()
            evaluate_module.evaluate(
                scenario, bundle, attacks=["uniform", "learned"], epsilons=[0.025, 0.05], episodes=100
            )
            wall, cpu = time.perf_counter() - w, time.process_time() - c
            print(
                f"Table II protocol: {wall:.2f} s wall, {cpu:.2f} s CPU; certificates: {spent['calls']} calls, "
                f"{spent['cpu']:.4f} s CPU ({spent['cpu'] / cpu:.2%} of the CPU; "
                f"{spent['cpu'] / spent['calls'] * 1000:.2f} ms CPU each)",
                flush=True,
            )
    finally:
        evaluate_module.certify_action_shift = original
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
