"""Sub-commands over harvest_core: presets, simulate, evaluate (harvest_cli.evaluate_command),
policy init|inspect."""

from __future__ import annotations

import argparse
import json
from typing import Any

from harvest_cli.evaluate_command import register_evaluate
from harvest_cli.inputs import SCENARIO_HELP, read_json
from harvest_cli.output import print_json, write_atomic
from harvest_core.errors import HarvestError


def cmd_presets(args: argparse.Namespace) -> int:
    from harvest_core.sim.scenario import PRESETS

    if args.json:
        print_json({name: s.model_dump(mode="json") for name, s in PRESETS.items()})
        return 0
    for name, s in PRESETS.items():
        print(
            f"preset:{name:18s} {s.n_agents} agents, {s.n_targets} targets, max_steps {s.max_steps}, height {s.height}"
        )
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from harvest_core.sim.scenario import load_scenario
    from harvest_core.sim.simulate import parse_actions, simulate

    scenario = load_scenario(args.scenario)
    actions = parse_actions(read_json(args.actions, "actions file"), scenario.n_agents)
    print_json(simulate(scenario, actions))
    return 0


def cmd_policy_init(args: argparse.Namespace) -> int:
    from harvest_cli.policy_commands import refuse_overwrite
    from harvest_core.policies.network import init_network
    from harvest_core.sim.scenario import load_scenario

    refuse_overwrite(args.out, args.force)
    scenario = load_scenario(args.scenario)
    from harvest_wire.policy import MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH

    if not len(args.hidden) <= MAX_HIDDEN_LAYERS or any(not 1 <= h <= MAX_HIDDEN_WIDTH for h in args.hidden):
        raise HarvestError(
            f"--hidden takes at most {MAX_HIDDEN_LAYERS} layer sizes, each between 1 and {MAX_HIDDEN_WIDTH}"
        )
    net = init_network(
        scenario, hidden=args.hidden, activation=args.activation, action_head=args.action_head, seed=args.seed
    )
    bundle, data = net.to_bundle()
    write_atomic(args.out, data)
    print(json.dumps({"out": args.out, "sha256": bundle.sha256, "manifest": bundle.manifest.model_dump()}))
    return 0


def _json_or_text(value: str) -> Any:
    try:
        parsed = json.loads(value)
    except (json.JSONDecodeError, RecursionError):
        return value
    return parsed if isinstance(parsed, dict | list) else value


def cmd_policy_inspect(args: argparse.Namespace) -> int:
    from harvest_core.policies.bundle import inspect_bundle

    info = inspect_bundle(args.policy)  # validates the whole file, without importing torch
    # Entries such as harvest.training are JSON inside a string (safetensors metadata is
    # str -> str): print them as the objects they are.
    info["metadata"] = {key: _json_or_text(value) for key, value in info["metadata"].items()}
    print_json(info)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = subparsers.add_parser("presets", help="list the built-in scenarios", formatter_class=fmt)
    p.add_argument(
        "--json",
        action="store_true",
        help="print every preset's full scenario JSON, by name (for one scenario file: `presets show NAME`)",
    )
    p.set_defaults(func=cmd_presets)
    from harvest_cli.catalog_commands import register_presets_show

    register_presets_show(p)

    p = subparsers.add_parser(
        "simulate",
        help="replay fixed actions and print the ECT accounting",
        formatter_class=fmt,
        description="Replay [[[rho, alpha] per agent] per step]; steps beyond the list hover (rho = 0); "
        "stops when done. Prints JSON: steps, completed, ect, hover_time, travel_time, target_completion_times, "
        "target_estimated, and per-step collected and positions (N+1 rows).",
    )
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument("--actions", required=True, help="JSON file of actions (- for stdin)")
    p.set_defaults(func=cmd_simulate)

    register_evaluate(subparsers, fmt)

    policy = subparsers.add_parser("policy", help="create or inspect policy bundles")
    psub = policy.add_subparsers(dest="policy_command", metavar="SUBCOMMAND")
    p = psub.add_parser("init", help="write a randomly initialised, valid bundle", formatter_class=fmt)
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument("--hidden", nargs="+", type=int, default=[64, 64], help="hidden layer sizes")
    p.add_argument("--activation", choices=["tanh", "relu"], default="tanh")
    p.add_argument("--action-head", choices=["polar_clip", "unit_squash", "lattice"], default="polar_clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="where to write the .safetensors file")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.set_defaults(func=cmd_policy_init)
    p = psub.add_parser("inspect", help="validate a bundle and print its manifest and tensor shapes")
    p.add_argument("policy", help="policy bundle (.safetensors)")
    p.set_defaults(func=cmd_policy_inspect)
    from harvest_cli.policy_commands import register_import

    register_import(psub)
