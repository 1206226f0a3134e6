"""Table I of the paper: PPO with the Lagrangian, large, and no terminal penalty, several seeds
each, scored by the paper's protocol (SPEC v2 §4, `termination: "data"`), and the learning-curve
figure like the paper's Fig. 6 (mean ± std band over seeds per penalty).

    .venv/bin/python benchmarks/table1_penalties.py --seeds 0 1 2 3 4 5 6 7 8 9 --jobs 2 \
        --out docs/table1.json --figure docs/table1_curves.png

Each run trains from scratch with `harvest_core.training.ppo.train` (the code of `harvest
train`) and reports its *final* parameters (no best-of selection): nominal ECT (deterministic
mean action, exact simulator, the scenario's max_steps) and the authors' "final steps" (N plus
the *sum* of the agents' distances home, which is what their code prints; SPEC's ECT adds the
largest distance over rho_max instead). Runs are independent processes with one torch thread
each; a run is bit-identical for a seed on the same machine, whatever --jobs is.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import torch

from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import Scenario, load_scenario
from harvest_core.training.ppo import PPOConfig, train
from harvest_core.training.rewards import PENALTIES, PenaltyConfig

PAPER = {"lagrangian": "18.08 ± 0.845", "large": "105.79 ± 33.8", "none": "27.84 ± 0.665"}


@torch.no_grad()
def final_episode(scenario: Scenario, net: PolicyNetwork) -> dict[str, Any]:
    """The mean-action episode of `net`: SPEC ECT and the authors' final steps."""
    env = BatchedEnv(scenario, 1)
    head = net.manifest.action_head

    def act(obs: torch.Tensor, episodes: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return polar_action(net.mean_output(obs), head, env.rho_max)

    state = play(env, act)
    out = env.outcome(state)
    home = torch.linalg.vector_norm(state.positions[0] - env.tensors.finals, dim=-1)
    steps = int(out.steps[0])
    return {
        "nominal_ect": float(out.ect[0]),
        "steps": steps,
        "completed": bool(out.completed[0]),
        "authors_final_steps": steps + float(home.sum()) + float(out.hover_time[0]),
    }


def one_run(scenario_ref: str, base: dict[str, Any], kind: str, seed: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    scenario = load_scenario(scenario_ref)
    cfg = dataclasses.replace(
        PPOConfig.from_dict(base),
        seed=seed,
        keep_best=False,
        penalty=PenaltyConfig(**{**base["penalty"], "kind": kind}),
    )
    t0 = time.perf_counter()
    res = train(scenario, cfg)
    curve = [(r["env_steps"], r["eval_ect"]) for r in res.curve if not math.isnan(r["eval_ect"])]
    return {
        "penalty": kind,
        "seed": seed,
        **final_episode(scenario, res.net),
        "curve": curve,
        "env_steps": res.env_steps,
        "wall_s": time.perf_counter() - t0,
    }


def _mean_sd(xs: list[float]) -> str:
    return f"{statistics.mean(xs):.2f} ± {statistics.stdev(xs) if len(xs) > 1 else 0.0:.2f}"


def table(rows: list[dict[str, Any]], kinds: list[str]) -> str:
    lines = [
        "| penalty | runs | final nominal ECT (SPEC) | authors' final steps | completed | paper (30 runs) |",
        "|---|---|---|---|---|---|",
    ]
    for kind in kinds:
        sel = [r for r in rows if r["penalty"] == kind]
        lines.append(
            f"| {kind} | {len(sel)} | {_mean_sd([r['nominal_ect'] for r in sel])} | "
            f"{_mean_sd([r['authors_final_steps'] for r in sel])} "
            f"| {sum(r['completed'] for r in sel)}/{len(sel)} | {PAPER.get(kind, '')} |"
        )
    return "\n".join(lines)


def figure(path: Path, rows: list[dict[str, Any]], kinds: list[str], title: str) -> None:
    """Nominal ECT at the evaluation points against env steps: mean line, ± std band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for kind in kinds:
        curves = [r["curve"] for r in rows if r["penalty"] == kind]
        length = min(len(c) for c in curves)
        xs = np.array([x for x, _ in curves[0][:length]])
        ys = np.array([[y for _, y in c[:length]] for c in curves])
        mean, sd = ys.mean(axis=0), ys.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros(length)
        ax.plot(xs, mean, label=f"{kind} ({len(curves)} seeds)")
        ax.fill_between(xs, mean - sd, mean + sd, alpha=0.25)
    ax.set_yscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("nominal ECT (mean action, exact simulator)")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="preset:paper-4-targets")
    p.add_argument("--steps", type=int, default=2_000_000, help="env steps per run")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    p.add_argument("--penalties", nargs="+", choices=PENALTIES, default=list(PENALTIES))
    p.add_argument(
        "--config",
        default="{}",
        help="JSON of further PPOConfig fields (the same for every run); "
        '"penalty" may set lambda_travel / lambda_data / large_penalty',
    )
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (one process and one thread each)")
    p.add_argument("--out", type=Path, default=None, help="write the raw results as JSON")
    p.add_argument("--figure", type=Path, default=None, help="write the learning-curve PNG")
    args = p.parse_args(argv)
    extra = json.loads(args.config)
    penalty = extra.pop("penalty", {})
    base = PPOConfig(total_steps=args.steps, log_every=10**9, checkpoint_every=10**9, **extra).to_dict()
    base["penalty"] = {**base["penalty"], **penalty}
    jobs = [(args.scenario, base, kind, seed) for kind in args.penalties for seed in args.seeds]
    rows: list[dict[str, Any]] = []
    with ExitStack() as stack:
        # One run at a time stays in this process (and in a test's); more go to a pool.
        mapper = stack.enter_context(ProcessPoolExecutor(max_workers=args.jobs)).map if args.jobs > 1 else map
        for row in mapper(one_run, *zip(*jobs, strict=True)):
            rows.append(row)
            shown = {k: v for k, v in row.items() if k != "curve"}
            print(f"[{len(rows)}/{len(jobs)}] {json.dumps(shown)}", file=sys.stderr, flush=True)
    print(table(rows, args.penalties))
    if args.out is not None:
        args.out.write_text(
            json.dumps({"scenario": args.scenario, "steps": args.steps, "config": base, "runs": rows}, indent=1)
        )
    if args.figure is not None:
        figure(
            args.figure,
            rows,
            args.penalties,
            f"{args.scenario.removeprefix('preset:')}: terminal penalties, {args.steps:.0e} steps per run",
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
