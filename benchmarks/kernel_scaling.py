"""Cost per agent-target pair per episode-step at large M x T (issue 15 item 2), as ratios in one run.

For each size M x T a scenario is built here (targets uniform in a square that grows with
sqrt(T), agents starting on its left edge; 50 steps), and a random 64x64 tanh policy that
moves (rho bias 0.8) is evaluated nominal + uniform at eps 0.05. The whole cost of the
uniform condition per pair-step (integral, completion instants, policy, noise, budget check,
scoring) is the marginal CPU time (this process's; a shared machine's load inflates wall time
much more than CPU time) (time(E2) - time(E1)) / (pair-steps(E2) - pair-steps(E1)), so fixed
costs cancel; pair-steps = episodes x mean steps x M x T. The nominal condition is
deterministic and simulated once, so it is a fixed cost.

Beside it, in the same run: a naive numpy evaluation of the rate at six Gauss-Legendre points
per move over the same batch (E2 episodes x M x T, one step), per pair. The goal: the whole
cost at least 2x below the naive one (4x aimed at).

Then the cost per episode of one size at several numbers of episodes, each in a fresh process,
with that process's peak RSS (and its growth over a 4-episode warm-up run): both should be
flat per episode.

Usage: PYTHONPATH=$PWD .venv/bin/python benchmarks/kernel_scaling.py [--sizes 3x4,10x30,30x100] [--episodes 2000]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import Scenario, parse_scenario


def scenario_of(agents: int, targets: int, steps: int = 50, seed: int = 0) -> Scenario:
    """Targets uniform in a square of side 5 sqrt(T) (about the preset's density); agents
    spread along the left edge, each to fly to the right edge."""
    rng = np.random.default_rng(seed)
    side = 5.0 * math.sqrt(targets)
    ys = np.linspace(0.0, side, agents + 2)[1:-1]
    return parse_scenario(
        {
            "name": f"bench-{agents}x{targets}",
            "targets": [
                {"position": [float(x), float(y)], "data": float(d), "bandwidth": float(b), "k": 0.7}
                for (x, y), d, b in zip(
                    rng.uniform(0, side, (targets, 2)),
                    rng.uniform(1, 6, targets),
                    rng.uniform(0.5, 2, targets),
                    strict=True,
                )
            ],
            "agents": [{"start": [0.0, float(y)], "final": [side, float(y)]} for y in ys],
            "height": 0.5,
            "rho_max": 1.0,
            "max_steps": steps,
            "arrive_tol": 0.05,
            "termination": "data",
            "bounds": [[0.0, side], [0.0, side]],
        }
    )


def moving_bundle(scenario: Scenario):
    net = init_network(scenario, hidden=(64, 64), seed=0)
    net.actor[-1].bias.data[0::2] = 0.8  # rho: the agents move, so every step integrates a real move
    bundle, _ = net.to_bundle()
    return bundle


def run(scenario: Scenario, bundle, episodes: int) -> tuple[float, float]:
    """CPU seconds of one evaluation (nominal + uniform 0.05) and the uniform condition's pair-steps."""
    start = time.process_time()
    report = evaluate(scenario, bundle, attacks=["uniform"], epsilons=[0.05], episodes=episodes, seed=1)
    cpu = time.process_time() - start
    steps = report["conditions"][1]["steps_mean"] * episodes
    return cpu, steps * scenario.n_agents * scenario.n_targets


def naive_six_point(
    start: np.ndarray, end: np.ndarray, target_xy: np.ndarray, bandwidth: np.ndarray, k: np.ndarray, height: float
) -> np.ndarray:
    """Data harvested per (episode, target) over one move, the rate at 6 Gauss points: (E, T)."""
    nodes, weights = np.polynomial.legendre.leggauss(6)
    total = np.zeros(start.shape[:2] + target_xy.shape[:1])
    for t, w in zip((nodes + 1) / 2, weights / 2, strict=True):
        p = start + t * (end - start)
        d2 = ((p[:, :, None, :] - target_xy) ** 2).sum(-1) + height * height
        total += w * bandwidth * np.log2(1.0 + k / d2)
    return total.sum(axis=1)


def naive_batch(scenario: Scenario, episodes: int) -> tuple[np.ndarray, ...]:
    """One step's moves of `episodes` episodes, and the targets' numbers, for the naive rule."""
    rng = np.random.default_rng(0)
    side = scenario.bounds[0][1] if scenario.bounds else 10.0
    m = scenario.n_agents
    start = rng.uniform(0, side, (episodes, m, 2))
    angle = rng.uniform(0, 2 * np.pi, (episodes, m))
    end = start + np.stack([np.cos(angle), np.sin(angle)], -1)
    s = np.array([tg.position for tg in scenario.targets])
    bw, k = np.array([tg.bandwidth for tg in scenario.targets]), np.array([tg.k for tg in scenario.targets])
    return start, end, s, bw, k


def ratio_in_rounds(
    scenario: Scenario, bundle, e1: int, e2: int, naive_episodes: int, rounds: int
) -> tuple[float, float]:
    """(whole ns per pair-step, naive ns per pair), each the minimum over interleaved rounds:
    a burst of load on a shared machine then hits both sides of the ratio alike."""
    run(scenario, bundle, min(e1, 8))  # warm-up: first-call costs (numba's cached code) out of the way
    batch = naive_batch(scenario, naive_episodes)
    pairs = naive_episodes * scenario.n_agents * scenario.n_targets
    small, large, naive = [], [], []
    for _ in range(rounds):
        small.append(run(scenario, bundle, e1))
        large.append(run(scenario, bundle, e2))
        begin = time.process_time()
        naive_six_point(*batch, scenario.height)
        naive.append(time.process_time() - begin)
    (w1, p1), (w2, p2) = min(small), min(large)
    return 1e9 * (w2 - w1) / (p2 - p1), 1e9 * min(naive) / pairs


def one_run(size: str, episodes: int, steps: int) -> dict[str, float]:
    """One evaluation in a fresh process: its CPU time, pair-steps and peak RSS."""
    code = (
        f"import json, resource, sys, torch; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        "torch.set_num_threads(1)\n"
        f"from kernel_scaling import scenario_of, moving_bundle, run\n"
        f"s = scenario_of({size.replace('x', ', ')}, {steps}); b = moving_bundle(s); run(s, b, 4)\n"
        f"base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        f"cpu, pairs = run(s, b, {episodes})\n"
        f"print(json.dumps([cpu, pairs, base, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss]))"
    )
    done = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    cpu, pairs, base, peak = json.loads(done.stdout.splitlines()[-1])
    return {"cpu": cpu, "pairs": pairs, "rss_mib": peak / 1024, "rss_over_warm_mib": (peak - base) / 1024}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="3x4,10x30,30x100", help="M x T, comma-separated")
    parser.add_argument(
        "--episodes",
        type=int,
        default=2000,
        help="E2 of the marginal (E1 = E2 / 4), at most 1.5e6 / (M * T); the naive batch is always this many episodes",
    )
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument(
        "--flat",
        default="3x4:4000,16000,32000;30x100:100,400,1600",
        help="SIZE:E,E,...[;...]: cost per episode at these numbers of episodes ('' to skip)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds (min of each figure)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for size in args.sizes.split(","):
        m, t = (int(x) for x in size.split("x"))
        scenario = scenario_of(m, t, args.steps)
        bundle = moving_bundle(scenario)
        e2 = max(8, min(args.episodes, int(1.5e6 // (m * t))))
        e1 = max(2, e2 // 4)
        whole, naive = ratio_in_rounds(scenario, bundle, e1, e2, args.episodes, args.repeats)
        whole_ns, naive_ns = round(whole, 1), round(naive, 1)
        rows.append(
            {
                "size": size,
                "episodes": [e1, e2],
                "whole_ns_per_pair_step": whole_ns,
                "naive_six_point_ns_per_pair": naive_ns,
                # Of the printed figures, so that the line reads consistently; None when a tiny
                # run's marginal is lost in the noise (0 or below).
                "ratio": round(naive_ns / whole_ns, 2) if whole_ns > 0 else None,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    flat = []
    for spec in filter(None, args.flat.split(";")):
        size, counts = spec.split(":")
        for e in (int(c) for c in counts.split(",")):
            got = one_run(size, e, args.steps)
            flat.append(
                {
                    "size": size,
                    "episodes": e,
                    "ms_per_episode": round(1e3 * got["cpu"] / e, 3),
                    "ns_per_pair_step": round(1e9 * got["cpu"] / got["pairs"], 1),
                    "peak_rss_mib": round(got["rss_mib"]),
                    "peak_rss_over_warm_up_mib": round(got["rss_over_warm_mib"]),
                }
            )
            print(json.dumps(flat[-1]), flush=True)
    print(json.dumps({"sizes": rows, "flat": flat}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
