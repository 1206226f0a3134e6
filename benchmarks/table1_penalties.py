"""Table I of the paper: final performance of PPO with the Lagrangian, large, and no terminal
penalty, over several seeds at a reduced budget.

    .venv/bin/python benchmarks/table1_penalties.py --scenario preset:paper-4-targets \
        --steps 600000 --seeds 0 1 2 --out docs/table1.json

Each run trains from scratch with `harvest_core.training.ppo.train` (the same code as
`harvest train`) and reports the final policy's nominal ECT (deterministic mean action, exact
simulator, the scenario's max_steps), the paper's metric (the steps to complete, or the
scenario's max_steps when the mean-action episode does not complete), the best nominal ECT
seen at the evaluation points, and the ECT of the last training episodes (sampled actions,
training horizon). Prints a Markdown table (mean ± std over seeds, ddof 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from harvest_core.env import BatchedEnv
from harvest_core.policy import PolicyNetwork, polar_action
from harvest_core.scenario import Scenario, load_scenario
from harvest_core.training.ppo import PPOConfig, train
from harvest_core.training.rewards import PENALTIES, PenaltyConfig


@torch.no_grad()
def steps_to_complete(scenario: Scenario, net: PolicyNetwork) -> tuple[int, bool]:
    env = BatchedEnv(scenario, 1)
    state = env.initial_state()
    while bool(env.live(state).any()):
        rho, alpha = polar_action(net.mean_output(env.observe(state)), net.manifest.action_head, env.rho_max)
        state = env.step(state, rho, alpha).state
    done = bool(state.done[0])
    return (int(state.steps[0]) if done else scenario.max_steps), done


def _sd(xs: list[float]) -> float:
    return statistics.stdev(xs) if len(xs) > 1 else 0.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="preset:paper-4-targets")
    p.add_argument("--steps", type=int, default=600_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--penalties", nargs="+", choices=PENALTIES, default=list(PENALTIES))
    p.add_argument("--config", default="{}", help="JSON of further PPOConfig fields (the same for every run)")
    p.add_argument("--out", type=Path, default=None, help="write the raw results as JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    base = PPOConfig(total_steps=args.steps, log_every=10**9, checkpoint_every=10**9, **json.loads(args.config))
    rows = []
    for kind in args.penalties:
        for seed in args.seeds:
            cfg = dataclasses.replace(base, seed=seed, penalty=PenaltyConfig(kind=kind))
            t0 = time.perf_counter()
            # keep_best is a model-selection choice; Table I compares the *final* policies.
            res = train(scenario, dataclasses.replace(cfg, keep_best=False))
            steps, done = steps_to_complete(scenario, res.net)
            evals = [r["eval_ect"] for r in res.curve if not math.isnan(r["eval_ect"])]
            rows.append({"penalty": kind, "seed": seed, "nominal_ect": res.final_ect, "steps_to_complete": steps, "completed": done,
                         "best_nominal_ect": min(evals), "train_ect": res.curve[-1]["train_ect"],
                         "env_steps": res.env_steps, "wall_s": time.perf_counter() - t0})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print("| penalty | seeds | final nominal ECT | steps to complete (N_max if not) | completed | best nominal ECT during training | final training-episode ECT |\n|---|---|---|---|---|---|---|")
    for kind in args.penalties:
        sel = [r for r in rows if r["penalty"] == kind]
        ect = [r["nominal_ect"] for r in sel]
        stc = [r["steps_to_complete"] for r in sel]
        best = [r["best_nominal_ect"] for r in sel]
        tr = [r["train_ect"] for r in sel]
        print(f"| {kind} | {len(sel)} | {statistics.mean(ect):.2f} ± {_sd(ect):.2f} | {statistics.mean(stc):.2f} ± {_sd(stc):.2f} | {sum(r['completed'] for r in sel)}/{len(sel)} "
              f"| {statistics.mean(best):.2f} ± {_sd(best):.2f} | {statistics.mean(tr):.2f} ± {_sd(tr):.2f} |")
    if args.out is not None:
        args.out.write_text(json.dumps({"scenario": args.scenario, "steps": args.steps, "config": base.to_dict(), "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
