"""Can a memoryless policy survive `environment-worst`? A rule on SPEC §5's observation only.

    python benchmarks/robust_hedge.py --preset paper-4-targets \
        --policy policies/paper-4-targets-robust-stage1.safetensors --target 0 --below 4.45 \
        --radius 1.0 --slow 0.7 [--agents 0 1 2] [--r 0.1]

The controller is the policy's mean action, except that every listed agent within `radius` of
target `target` moves at `slow` x its rho while that target's collected data is below `below`
(raw units): a hedge that harvests a slow target a little longer before leaving it, whatever
world it is in. It reads positions and collected data, nothing else (no memory, no world
parameters). Prints its nominal ECT and its worst ECT over every vertex of the
`environment-uniform` box {1 - r, 1 + r}^(3T) (SPEC §6b's `environment-worst` set), through the
batched env that training and evaluation use.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harvest_core.policies.bundle import load_bundle  # noqa: E402
from harvest_core.policies.network import PolicyNetwork, polar_action  # noqa: E402
from harvest_core.sim.env import BatchedEnv  # noqa: E402
from harvest_core.sim.rollout import play  # noqa: E402
from harvest_core.sim.scenario import load_scenario  # noqa: E402
from harvest_core.training.disrupted import apply_rows  # noqa: E402
from harvest_core.training.disruption_mixture import undisrupted  # noqa: E402
from harvest_core.training.worst_cases import box_vertices  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper-4-targets")
    p.add_argument("--policy", type=Path, required=True)
    p.add_argument("--target", type=int, default=0, help="0-based target of the hedge")
    p.add_argument("--below", type=float, required=True, help="hedge while that target's collected data is below")
    p.add_argument("--radius", type=float, default=1.0, help="agents this close to the target hedge")
    p.add_argument("--slow", type=float, default=0.7, help="rho factor while hedging (1: the policy as is)")
    p.add_argument("--agents", type=int, nargs="+", default=None, help="agents that hedge (default: all)")
    p.add_argument("--r", type=float, default=0.1, help="relative half-width of the box")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    scenario = load_scenario(f"preset:{args.preset}")
    net = PolicyNetwork.from_bundle(load_bundle(args.policy))
    m, t = scenario.n_agents, scenario.n_targets
    hedging = torch.zeros(m, dtype=torch.bool)
    hedging[args.agents if args.agents is not None else list(range(m))] = True
    target = torch.tensor(scenario.targets[args.target].position, dtype=torch.float64)

    def ects(factors: torch.Tensor) -> torch.Tensor:
        env = BatchedEnv(scenario, factors.shape[0])
        rows = undisrupted(factors.shape[0], m, t)._replace(factors=factors)
        state = apply_rows(env, env.initial_state(), None, rows)

        def act(seen: torch.Tensor, episodes: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
            rho, alpha = polar_action(net.mean_output(seen), net.manifest.action_head, env.rho_max)
            near = (seen[:, : 2 * m].view(-1, m, 2) - target).norm(dim=-1) < args.radius
            hold = near & (seen[:, 2 * m + args.target] < args.below)[:, None] & hedging
            return torch.where(hold, args.slow * rho, rho), alpha

        return env.outcome(play(env, act, state)).ect

    with torch.no_grad():
        nominal = float(ects(torch.ones(1, 3, t, dtype=torch.float64))[0])
        vertices = box_vertices(args.r, t, 2 ** (3 * t), torch.Generator().manual_seed(0))
        worst = ects(vertices)
    w = int(worst.argmax())
    print(
        f"{args.preset} {args.policy.name} hedge target {args.target} below {args.below:g} radius {args.radius:g} "
        f"slow {args.slow:g} agents {hedging.nonzero().squeeze(1).tolist()}: nominal {nominal:.3f}, "
        f"worst of {vertices.shape[0]} vertices at r {args.r:g} {float(worst[w]):.3f} "
        f"({float(worst[w]) / nominal:.2f}x nominal), factors k/bandwidth/data {vertices[w].tolist()}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
