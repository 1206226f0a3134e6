"""Speed and memory of `harvest evaluate` (issue 2), measured as ratios in one run.

1. Marginal cost per episode of the batched evaluator (nominal + uniform at eps 0.05) against
   a one-episode-at-a-time loop in the style of the authors' code: a Python loop over agents
   and targets, a 10-point right Riemann sum per move, one forward pass per observation.
   Marginal = (time(n2) - time(n1)) / (n2 - n1) in CPU time of this process (one torch
   thread), so fixed costs cancel out and the load of a shared machine matters less.
2. Start-up: wall time of `harvest evaluate --episodes 1` as a subprocess.
3. Peak memory (max RSS) of `harvest evaluate --episodes 100000` as a subprocess.

Usage: .venv/bin/python benchmarks/evaluate_speed.py [--policy P|random|random-moving] [--skip-memory]

--policy random: a fresh random 64x64 tanh policy (orthogonal init, output gain 0.01), which
barely moves, so that both conditions run (nearly) all 100 steps: the issue's independent
check. random-moving: the same with a rho bias of 0.8 (episodes of about 20 steps).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from harvest_core.allocation import buffers_kept
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import PolicyNetwork, init_network
from harvest_core.sim.scenario import PRESETS, Scenario

ROOT = Path(__file__).resolve().parents[1]
HARVEST = str(Path(sys.executable).with_name("harvest"))


def authors_style_episode(scenario: Scenario, net: torch.nn.Module, epsilon: float, rng: np.random.Generator) -> float:
    """One episode as the authors' code runs it; returns its ECT (sum-free, SPEC accounting)."""
    pos = [list(a.start) for a in scenario.agents]
    data = [t.data for t in scenario.targets]
    got = [0.0] * len(data)
    (x_lo, x_hi), (y_lo, y_hi) = scenario.bounds
    h2 = scenario.height**2
    steps = 0
    for _ in range(scenario.max_steps):
        obs = [c for p in pos for c in p] + got
        if epsilon:
            obs = [o + rng.uniform(-epsilon, epsilon) for o in obs]
        with torch.no_grad():
            out = net(torch.tensor([obs], dtype=torch.float32))[0].tolist()
        for j in range(len(pos)):
            rho = min(max(out[2 * j], 0.0), scenario.rho_max)
            alpha = out[2 * j + 1]
            new = [
                min(max(pos[j][0] + rho * math.cos(alpha), x_lo), x_hi),
                min(max(pos[j][1] + rho * math.sin(alpha), y_lo), y_hi),
            ]
            for i, tg in enumerate(scenario.targets):
                acc = 0.0
                for m in range(1, 11):
                    px = pos[j][0] + m / 10 * (new[0] - pos[j][0])
                    py = pos[j][1] + m / 10 * (new[1] - pos[j][1])
                    d2 = (px - tg.position[0]) ** 2 + (py - tg.position[1]) ** 2 + h2
                    acc += tg.bandwidth * math.log2(1 + tg.k / d2) / 10
                got[i] = min(data[i], got[i] + acc)
            pos[j] = new
        steps += 1
        far = max(math.dist(p, a.final) for p, a in zip(pos, scenario.agents, strict=True))
        home = scenario.termination == "data" or far <= scenario.arrive_tol
        if all(d - g <= 1e-9 * max(1, d) for d, g in zip(data, got, strict=True)) and home:
            break
    return steps + far / scenario.rho_max


def float32_actor(net: PolicyNetwork) -> torch.nn.Module:
    layers: list[torch.nn.Module] = []
    for k, lin in enumerate(net.actor):
        layers.append(torch.nn.Linear(lin.in_features, lin.out_features))
        layers[-1].load_state_dict({n: v.float() for n, v in lin.state_dict().items()})
        if k < len(net.actor) - 1:
            layers.append(torch.nn.Tanh())

    class Normalised(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = torch.nn.Sequential(*layers)
            self.shift, self.scale = net.obs_shift.float(), net.obs_scale.float()

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.body((x - self.shift) / self.scale)

    return Normalised()


def timed(fn) -> float:
    """Wall seconds of fn() (for subprocesses)."""
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def cpu(fn) -> float:
    """CPU seconds of fn() in this process: on a shared machine, load inflates wall time far
    more than CPU time, and both sides of the ratio run here on one torch thread."""
    start = time.process_time()
    fn()
    return time.process_time() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default=str(ROOT / "policies" / "paper-4-targets.safetensors"))
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds (min CPU time of each figure)")
    parser.add_argument("--skip-startup", action="store_true")
    parser.add_argument("--episodes", type=int, default=5000, help="n2 of the batched marginal (n1 = n2 / 5)")
    parser.add_argument("--loop-episodes", type=int, default=30, help="a2 of the loop's marginal (a1 = a2 / 3)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    scenario = PRESETS["paper-4-targets"]
    policy_path = Path(args.policy)
    if args.policy in ("random", "random-moving"):
        net = init_network(scenario, hidden=(64, 64), seed=0)
        label = "random 64x64 tanh policy"
        if args.policy == "random-moving":
            net.actor[-1].bias.data[0::2] = 0.8
            label += " (rho bias 0.8)"
        bundle, data = net.to_bundle()
        policy_path = Path(tempfile.mkdtemp()) / f"{args.policy}.safetensors"
        policy_path.write_bytes(data)
    else:
        bundle, label = load_bundle(policy_path), policy_path.name
    actor = float32_actor(PolicyNetwork.from_bundle(bundle))
    conditions = {"attacks": ["uniform"], "epsilons": [0.05]}

    n1, n2 = args.episodes // 5, args.episodes
    evaluate(scenario, bundle, episodes=10, **conditions)  # warm-up (and numba's compiled loops loaded)
    rng = np.random.default_rng(0)
    a1, a2 = args.loop_episodes // 3, args.loop_episodes

    def authors(n: int) -> None:
        for _ in range(n):
            authors_style_episode(scenario, actor, 0.0, rng)  # nominal
            authors_style_episode(scenario, actor, 0.05, rng)  # uniform

    # Interleaved rounds, the minimum of each of the four figures: on a shared machine a burst
    # of load then hits both sides of the ratio alike, and the minimum is the least disturbed.
    figures: dict[str, list[float]] = {"t1": [], "t2": [], "s1": [], "s2": []}
    for _ in range(args.repeats):
        # As `harvest evaluate` and a worker run it: inside buffers_kept (harvest_core.allocation).
        with buffers_kept():
            figures["t1"].append(cpu(lambda: evaluate(scenario, bundle, episodes=n1, **conditions)))
            figures["t2"].append(cpu(lambda: evaluate(scenario, bundle, episodes=n2, **conditions)))
        figures["s1"].append(cpu(lambda: authors(a1)))
        figures["s2"].append(cpu(lambda: authors(a2)))
    t1, t2, s1, s2 = (min(figures[key]) for key in ("t1", "t2", "s1", "s2"))
    batched = (t2 - t1) / (n2 - n1)
    loop = (s2 - s1) / (a2 - a1)
    steps = evaluate(scenario, bundle, episodes=1)["conditions"][0]["steps_mean"]
    uniform_steps = evaluate(scenario, bundle, episodes=200, **conditions)["conditions"][1]["steps_mean"]

    def harvest_evaluate(*extra: str) -> list[str]:
        return [HARVEST, "evaluate", "--scenario", "preset:paper-4-targets", "--policy", str(policy_path), *extra]

    cmd = harvest_evaluate("--episodes", "1", "--quiet")
    startup = (
        None
        if args.skip_startup
        else min(timed(lambda: subprocess.run(cmd, check=True, capture_output=True)) for _ in range(3))
    )

    result = {
        "policy": label,
        "nominal_steps": steps,
        "uniform_steps_mean": uniform_steps,
        "batched_marginal_ms_per_episode": 1e3 * batched,
        "authors_loop_marginal_ms_per_episode": 1e3 * loop,
        "speedup": loop / batched if batched > 0 else None,  # None: a tiny run's marginal lost in the noise
        "startup_s": startup,
    }
    if not args.skip_memory:
        cmd = harvest_evaluate("--episodes", "100000", "--attack", "uniform", "--epsilon", "0.05", "--quiet")
        wall = timed(lambda: subprocess.run(cmd, check=True, capture_output=True))
        result["episodes_100k_wall_s"] = wall
        result["episodes_100k_max_rss_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
