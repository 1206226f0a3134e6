"""`harvest plan` and `harvest baseline astar|ddqn` (SPEC v2 §8): plans for a scenario, each
printed as JSON `{"ect", "steps", "lower_bound", "actions", ...}` whose `actions` replayed by
`harvest simulate` give that `ect` (every number is the exact simulator's). `harvest bound`
(SPEC v3 §4): the proved lower bound no plan beats, `{"lower_bound", "simple_lower_bound",
"method", "certificate", ...}`, its certificate re-checked before it is printed. Progress goes to
stderr, one line per stage, so stdout stays clean JSON."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any, TypeVar

from harvest_cli.inputs import SCENARIO_HELP
from harvest_cli.output import print_json, write_atomic
from harvest_core.errors import HarvestError
from harvest_core.planning import MAX_TIME_LIMIT

Number = TypeVar("Number", int, float)


def _say(quiet: bool):
    def say(message: str) -> None:
        if not quiet:
            print(message, file=sys.stderr, flush=True)

    return say


def _bounded(
    convert: Callable[[str], Number], expected: str, accept: Callable[[Number], bool], bounds: str
) -> Callable[[str], Number]:
    """An argparse type: `convert` the text, then `accept` the value; a one-line error for
    either ("expected {expected}, got ...", "must be {bounds}")."""

    def parse(text: str) -> Number:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {bounds}")
        return value

    return parse


_positive = _bounded(
    float,
    "a number of seconds",
    lambda v: 0 < v <= MAX_TIME_LIMIT,
    f"between 0 (excluded) and {MAX_TIME_LIMIT:.0f} seconds",
)
_ect = _bounded(float, "a number", lambda v: 0 < v < 1e12, "a positive ECT")
_weight = _bounded(float, "a number", lambda v: 0 <= v <= 1e6, "a weight from 0 to 1e6")


def _seed(text: str) -> int:
    from harvest_core.evaluation.report import MAX_SEED  # only when a seed is parsed, so that start-up stays light

    return _bounded(int, "an integer", lambda v: 0 <= v <= MAX_SEED, "an integer from 0 to 2^63 - 1")(text)


def _int_in(low: int, high: int) -> Callable[[str], int]:
    """An argparse type for an integer in [low, high], with a one-line error."""
    return _bounded(int, "an integer", lambda v: low <= v <= high, f"an integer from {low} to {high}")


def plan_output(
    scenario: Any, source: str, actions: list, result: dict[str, Any], extra: dict[str, Any]
) -> dict[str, Any]:
    """The JSON every planner prints: the simulator's numbers, the bound, the gap to it."""
    from harvest_core.planning.bounds import lower_bound_terms

    lb = lower_bound_terms(scenario)
    return {
        "source": source,
        "ect": result["ect"],
        "steps": result["steps"],
        "completed": result["completed"],
        "lower_bound": lb.value,
        "lower_bound_terms": {"travel": lb.travel, "data": lb.data},
        "gap_to_lower_bound": result["ect"] / lb.value - 1.0,
        "termination": scenario.termination,
        "target_completion_times": result["target_completion_times"],
        **extra,
        "actions": [[list(pair) for pair in row] for row in actions],
    }


def _emit(obj: dict[str, Any], out: str | None) -> None:
    if out:
        write_atomic(out, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())
    print_json(obj)


def cmd_plan(args: argparse.Namespace) -> int:
    import torch

    from harvest_core.planning.optimize import PlannerSettings, plan, rescore
    from harvest_core.sim.scenario import load_scenario

    torch.set_num_threads(1)  # the targets are for one core; one thread also fixes the bits
    scenario = load_scenario(args.scenario)
    settings = PlannerSettings(restarts=args.restarts, iterations=args.iterations)
    started, cpu = time.monotonic(), time.process_time()
    found = plan(scenario, seed=args.seed, time_limit=args.time_limit, settings=settings, progress=_say(args.quiet))
    result, actions = rescore(scenario, found.actions)
    if abs(result["ect"] - found.ect) > 1e-9:  # cannot happen unless replay is not deterministic
        raise HarvestError(f"internal: the plan's ECT {found.ect} does not replay ({result['ect']})")
    extra = {
        "seed": args.seed,
        "horizon": found.horizon,
        "horizons_searched": {str(h): v if v != float("inf") else None for h, v in found.searched.items()},
        "stopped_by_time_limit": found.stopped_by_time_limit,
        "cpu_s": round(time.process_time() - cpu, 3),
        "wall_s": round(time.monotonic() - started, 3),
    }
    _emit(plan_output(scenario, "planner", actions, result, extra), args.out)
    return 0


def cmd_baseline_astar(args: argparse.Namespace) -> int:
    import torch

    from harvest_core.planning.astar import astar
    from harvest_core.sim.scenario import load_scenario
    from harvest_core.sim.simulate import simulate

    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    found = astar(
        scenario,
        time_limit=args.time_limit,
        improved=args.improved,
        max_nodes=args.max_nodes,
        progress=_say(args.quiet),
    )
    result = simulate(scenario, found.actions)
    extra = {
        "variant": "improved" if args.improved else "paper",
        "optimal_on_lattice": found.optimal,
        "search_estimate": found.estimate,
        "expanded": found.expanded,
        "generated": found.generated,
        "pruned": found.pruned,
        "cpu_s": round(found.cpu_s, 3),
    }
    _emit(
        plan_output(
            scenario, "astar-improved" if args.improved else "astar", found.actions[: result["steps"]], result, extra
        ),
        args.out,
    )
    return 0


def cmd_baseline_ddqn(args: argparse.Namespace) -> int:
    import torch

    from harvest_core.planning.ddqn import DDQNConfig, greedy_actions, load_q, save_q, train_ddqn
    from harvest_core.sim.scenario import load_scenario
    from harvest_core.sim.simulate import simulate

    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    say = _say(args.quiet)
    started, cpu = time.monotonic(), time.process_time()
    if args.load:
        params, manifest = load_q(args.load)
        if (manifest.n_agents, manifest.n_targets) != (scenario.n_agents, scenario.n_targets):
            raise HarvestError(
                f"{args.load} was trained for {manifest.n_agents} agents and {manifest.n_targets} targets, the "
                f"scenario has {scenario.n_agents} and {scenario.n_targets}"
            )
        info: dict[str, Any] = {"loaded": args.load}
    else:
        cfg = DDQNConfig(
            transitions=args.transitions,
            seed=args.seed,
            max_steps=args.train_max_steps,
            lambda_travel=args.lambda_travel,
        )
        params, log = train_ddqn(scenario, cfg, progress=lambda fraction, message: say(message))
        recent = log.returns[-100:]
        info = {
            "seed": args.seed,
            "transitions": cfg.transitions,
            "episodes": log.episodes,
            "train_return_last100": sum(recent) / len(recent) if recent else None,
            "train_wall_s": round(log.wall_s, 3),
        }
        if args.save:
            save_q(args.save, params, scenario, cfg)
            info["saved"] = args.save
    actions = greedy_actions(scenario, params)
    result = simulate(scenario, actions)
    info["cpu_s"], info["wall_s"] = round(time.process_time() - cpu, 3), round(time.monotonic() - started, 3)
    _emit(plan_output(scenario, "ddqn", actions[: result["steps"]], result, info), args.out)
    return 0


def cmd_bound(args: argparse.Namespace) -> int:
    from harvest_core.sim.scenario import load_scenario
    from harvest_core.verify.bound_certificate import CertificateError, verify_certificate
    from harvest_core.verify.lower_bound import proved_lower_bound

    scenario = load_scenario(args.scenario)
    started = time.monotonic()
    found = proved_lower_bound(
        scenario,
        time_limit=args.time_limit,
        upper=args.upper,
        max_table_mb=args.max_table_mb,
        progress=_say(args.quiet),
    )
    if found.certificate is not None:
        try:
            verify_certificate(scenario, found.certificate)
        except CertificateError as exc:  # cannot happen unless the prover and the check disagree
            raise HarvestError(f"internal: the certificate does not re-verify ({exc})") from None
    out = found.as_dict()
    out["wall_s"] = round(time.monotonic() - started, 3)
    _emit(out, args.out)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = subparsers.add_parser(
        "plan",
        help="open-loop trajectory planner; prints the best plan found as JSON",
        formatter_class=fmt,
        description="Gradient descent through the exact differentiable rollout, with random restarts and a search over "
        "the horizon; the plan is re-scored by the exact simulator. Deterministic for a seed unless "
        "--time-limit cuts the search (then stopped_by_time_limit is true). Progress on stderr.",
    )
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument(
        "--time-limit",
        type=_positive,
        default=60.0,
        metavar="SECONDS",
        help="CPU seconds of search (one thread, so one core; wall time on a busy machine is longer); the best "
        "plan so far is printed",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of the random restarts")
    p.add_argument("--restarts", type=_int_in(1, 1024), default=48, metavar="R", help="restarts per horizon (batched)")
    p.add_argument(
        "--iterations", type=_int_in(1, 100_000), default=250, metavar="I", help="gradient steps per horizon"
    )
    p.add_argument("--out", metavar="FILE", help="also write the JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_plan)

    baseline = subparsers.add_parser("baseline", help="the paper's baselines on the lattice of moves: astar, ddqn")
    bsub = baseline.add_subparsers(dest="baseline_command", metavar="BASELINE")
    p = bsub.add_parser(
        "astar",
        help="A* over {north, east, south, west, hover} moves of rho_max per agent",
        formatter_class=fmt,
        description="The paper's A* with its admissible heuristic (max of the straight flight home and the data at the "
        "maximal rate). When --time-limit runs out it prints the best plan seen (least N + hover + travel), "
        "as the paper did; optimal_on_lattice says whether the search finished. --improved adds duplicate "
        "detection and dominance pruning.",
    )
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument(
        "--time-limit", type=_positive, default=60.0, metavar="SECONDS", help="CPU seconds of search (one thread)"
    )
    p.add_argument("--improved", action="store_true", help="duplicate detection and dominance pruning")
    p.add_argument(
        "--max-nodes",
        type=_int_in(1, 50_000_000),
        default=2_000_000,
        metavar="N",
        help="stop when this many nodes are stored (memory)",
    )
    p.add_argument("--out", metavar="FILE", help="also write the JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_baseline_astar)

    p = bsub.add_parser(
        "ddqn",
        help="Double DQN on the 5^M joint moves; prints its greedy trajectory",
        formatter_class=fmt,
        description="Trains Double DQN with the Lagrangian reward (SPEC §4) on the joint moves "
        "{north, south, east, west, hover}^M of step rho_max, then prints the greedy episode as the same JSON as "
        "`harvest plan`. --save writes the Q-network as a policy bundle with action_head lattice (SPEC §5), which "
        "`harvest evaluate` scores under attack; --load replays one (any lattice bundle with ReLU).",
    )
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument(
        "--transitions",
        type=_int_in(1, 100_000_000),
        default=300_000,
        metavar="N",
        help="environment transitions to train on",
    )
    p.add_argument(
        "--train-max-steps",
        type=_int_in(1, 10_000),
        default=50,  # DDQNConfig's (a test holds them equal)
        metavar="N",
        help="training episode horizon (authors: 200)",
    )
    p.add_argument(
        "--lambda-travel",
        type=_weight,
        default=1.0,  # DDQNConfig's (a test holds them equal); the CLI does not import torch to parse
        metavar="W",
        help="weight of the travel time in the terminal penalty (1: the return is -ECT; the authors' 20 puts off "
        "completion far from home, docs/baselines.md)",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of initialisation, exploration and replay")
    p.add_argument("--save", metavar="FILE", help="write the trained Q-network (.safetensors)")
    p.add_argument("--load", metavar="FILE", help="skip training: replay this Q-network")
    p.add_argument("--out", metavar="FILE", help="also write the JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_baseline_ddqn)

    p = subparsers.add_parser(
        "bound",
        help="a proved lower bound on the ECT of any plan or policy, with its certificate",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Proves that no schedule of moves (continuous actions, rho <= rho_max, the exact integral) "
        "finishes before lower_bound: a Lagrangian relaxation of the data constraints, each agent bounded by a "
        "dynamic programme over grid cells with sound per-move harvest bounds, searched over the horizon. The "
        "certificate (multipliers, grid, per-agent bounds) is re-checked before it is printed. Never below the "
        "simple bound of SPEC §4. Progress on stderr.",
    )
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument(
        "--time-limit",
        type=_positive,
        default=600.0,
        metavar="SECONDS",
        help="CPU seconds of search; the best bound proved so far is printed",
    )
    p.add_argument(
        "--upper",
        type=_ect,
        default=None,
        metavar="ECT",
        help="an ECT known to be achievable (e.g. the best plan's): the search stops there",
    )
    p.add_argument(
        "--max-table-mb",
        type=_bounded(float, "a number of MB", lambda v: 1 <= v <= 100_000, "between 1 and 100000 MB"),
        default=240.0,
        metavar="MB",
        help="memory for the finest grid's move table: finer grids (more memory) prove tighter bounds",
    )
    p.add_argument("--out", metavar="FILE", help="also write the JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_bound)
