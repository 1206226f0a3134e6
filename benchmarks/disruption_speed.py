"""Speed of the disruptions (docs/benchmarks.md, issue 21 item 6), ratios in one run.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/disruption_speed.py --episodes 1000 --repeats 3

1. Per-episode cost of each random disruption (action-uniform, dropout, environment-uniform)
   against `uniform` on the same policy and episodes: one condition each, the best of
   --repeats CPU times (process time), and the ratio (the bar: <= 1.3).
2. environment-worst on paper-4-targets at r 0.1 with its default parameters (k, bandwidth,
   data: 2^12 vertices, every one flown): CPU seconds of the whole condition (the bar: <= 30).
3. environment-worst's local search (paper-5-targets, 15 dimensions: 2^15 vertices, over the
   enumeration limit) against as many random vertices as it flew: the worst ECT each found.
4. The cost model's estimate of disruption conditions (a random policy of each scenario's
   shape, which never completes, so every episode runs to max_steps: the case the estimate
   prices) against their measured CPU time (one unmeasured run, then the median of
   --repeats): requests other than benchmarks/cost_calibration.py's. Exits 1 when an
   estimate is outside +-30 % of its CPU time (--tolerance).
One torch thread. Writes its figures as JSON to --out (default: print only).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from harvest_core.attacks import get_attack
from harvest_core.attacks.base import AttackContext
from harvest_core.attacks.environment_worst import WorldSearch
from harvest_core.evaluation.cost import Network, estimate, request_work
from harvest_core.evaluation.evaluate import check_request, evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import PolicyNetwork, init_network
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


def cpu_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        fn()
        best = min(best, time.process_time() - start)
    return best


def per_episode(episodes: int, repeats: int) -> dict:
    scenario = load_scenario("preset:paper-4-targets")
    bundle = load_bundle(ROOT / "policies/paper-4-targets.safetensors")
    nominal = cpu_of(lambda: evaluate(scenario, bundle, episodes=episodes), repeats)
    out = {"episodes": episodes, "nominal_cpu_s": nominal, "conditions": {}}
    for attack, eps in (("uniform", 0.05), ("action-uniform", 0.1), ("dropout", 0.3), ("environment-uniform", 0.1)):
        total = cpu_of(
            lambda a=attack, e=eps: evaluate(scenario, bundle, attacks=[a], epsilons=[e], episodes=episodes), repeats
        )
        out["conditions"][attack] = {"epsilon": eps, "cpu_s": total - nominal}
    base = out["conditions"]["uniform"]["cpu_s"]
    for c in out["conditions"].values():
        c["ratio_to_uniform"] = c["cpu_s"] / base
    return out


def worst_enumeration() -> dict:
    scenario = load_scenario("preset:paper-4-targets")
    bundle = load_bundle(ROOT / "policies/paper-4-targets.safetensors")
    start = time.process_time()
    report = evaluate(scenario, bundle, attacks=["environment-worst"], epsilons=[0.1], episodes=100)
    condition = report["conditions"][1]
    return {
        "cpu_s_with_nominal": time.process_time() - start,
        "vertices": condition["diagnostics"]["vertices_flown"],
        "worst_ect": condition["worst_case"]["ect"],
        "nominal_ect": report["conditions"][0]["ect"]["mean"],
    }


def local_vs_random(seed: int) -> dict:
    scenario = load_scenario("preset:paper-5-targets")
    bundle = load_bundle(ROOT / "policies/paper-5-targets.safetensors")
    network = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)
    network.requires_grad_(False)
    attack = get_attack("environment-worst")
    settings = attack.settings_model()
    context = AttackContext(network, BatchedEnv(scenario, 1), 0.1, torch.Generator().manual_seed(seed))
    search = WorldSearch(context, list(settings.parameters))
    start = time.process_time()
    _, local_ect = search.local(settings)
    cpu = time.process_time() - start
    flown = search.flown
    g = torch.Generator().manual_seed(seed + 1)
    random = (2 * torch.randint(0, 2, (flown, len(search.dims)), generator=g) - 1).to(torch.int8)
    random_ect = float(search.ect(random).max())
    return {
        "dims": len(search.dims),
        "flown": flown,
        "local_ect": local_ect,
        "random_best_ect": random_ect,
        "cpu_s": cpu,
    }


def median_cpu_of(fn, repeats: int) -> float:
    """The median CPU time of `repeats` runs after one unmeasured (what loads on first use)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return statistics.median(times)


def cost_check(repeats: int) -> list[dict]:
    rows = []
    for ref, attack, eps, episodes, settings in (
        # uniform: the calibrated attack, measured in the same run (how far this machine is now from the fit)
        ("preset:paper-5-targets", "uniform", 0.05, 3000, None),
        ("preset:field-10x60", "uniform", 0.05, 30, None),
        ("preset:paper-4-targets", "environment-worst", 0.1, 100, None),
        ("preset:field-10x60", "failure", 0.5, 100, None),
        ("preset:field-10x60", "delay", 2, 100, None),
        ("preset:paper-5-targets", "dropout", 0.3, 3000, None),
        ("preset:paper-5-targets", "action-uniform", 0.1, 3000, None),
        ("preset:paper-5-targets", "environment-uniform", 0.1, 3000, None),
        ("preset:paper-5-targets", "environment-worst", 0.1, 100, None),  # 2^15 vertices: the local search
        ("preset:paper-5-targets", "action-optimal", 0.1, 100, {"generations": 5}),
    ):
        scenario = load_scenario(ref)
        net = init_network(scenario, seed=1)
        bundle, _ = net.to_bundle()
        given = {attack: settings} if settings else None
        checked = check_request([attack], [], given, attack_epsilons={attack: [eps]})
        parts = request_work(scenario, checked, Network.of_bundle(bundle), episodes)
        estimated = estimate(parts).seconds
        measured = median_cpu_of(
            lambda s=scenario, b=bundle, a=attack, e=eps, n=episodes, g=given: evaluate(
                s, b, attacks=[a], attack_epsilons={a: [e]}, episodes=n, attack_settings=g
            ),
            repeats,
        )
        rows.append(
            {
                "attack": attack,
                "epsilon": eps,
                "episodes": episodes,
                "estimated_s": estimated,
                "measured_s": measured,
                "ratio": measured / estimated,
                "estimate_over_cpu": estimated / measured,
            }
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--parts", nargs="*", default=["episode", "enumeration", "search", "cost"])
    parser.add_argument("--tolerance", type=float, default=0.3, help="cost: |estimate / CPU - 1| at most this")
    args = parser.parse_args()
    torch.set_num_threads(1)
    found: dict = {}
    if "episode" in args.parts:
        found["per_episode"] = per_episode(args.episodes, args.repeats)
        print(json.dumps(found["per_episode"], indent=1))
    if "enumeration" in args.parts:
        found["environment_worst_paper4"] = worst_enumeration()
        print(json.dumps(found["environment_worst_paper4"], indent=1))
    if "search" in args.parts:
        found["local_search_paper5"] = [local_vs_random(seed) for seed in (0, 1)]
        print(json.dumps(found["local_search_paper5"], indent=1))
    if "cost" in args.parts:
        found["cost_model"] = cost_check(args.repeats)
        print(json.dumps(found["cost_model"], indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(found, indent=1) + "\n")
    off = [r for r in found.get("cost_model", []) if abs(r["estimate_over_cpu"] - 1) > args.tolerance]
    for r in off:
        print(f"OFF: {r['attack']} {r['epsilon']}: estimate / CPU {r['estimate_over_cpu']:.2f}")
    return 1 if off else 0


if __name__ == "__main__":
    sys.exit(main())
