"""`harvest scenario generate`: a scenario of any size from a family (harvest_core.sim.scenario_families)."""

from __future__ import annotations

import argparse


def cmd_scenario_generate(args: argparse.Namespace) -> int:
    from harvest_cli.catalog_commands import emit_scenario
    from harvest_core.sim.scenario import parse_scenario
    from harvest_core.sim.scenario_families import family_scenario

    # Validated as any uploaded scenario would be: what is printed is what `--scenario` reads.
    scenario = parse_scenario(family_scenario(args.agents, args.targets, args.layout, args.seed, name=args.name))
    return emit_scenario(scenario, args.out)


def register(subparsers: argparse._SubParsersAction) -> None:
    from harvest_core.sim.scenario_families import LAYOUTS, MAX_FAMILY_AGENTS, MAX_FAMILY_TARGETS

    scenario = subparsers.add_parser("scenario", help="generate scenario files (sensor networks of any size)")
    sub = scenario.add_subparsers(dest="scenario_command", metavar="SUBCOMMAND")
    p = sub.add_parser(
        "generate",
        help="a scenario of M agents and T targets laid out as a family; prints SPEC §1 JSON",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="The paper's data, bandwidths and heights, on a field scaled to keep its target density; "
        "agents cross the field west to east. The same arguments give the same scenario. Layouts: uniform, "
        "clustered (around a few centres), grid (regular), corridor (a 4 x 1 strip).",
    )
    p.add_argument(
        "--agents", type=int, required=True, metavar="M", help=f"number of agents (1 to {MAX_FAMILY_AGENTS})"
    )
    p.add_argument(
        "--targets", type=int, required=True, metavar="T", help=f"number of targets (1 to {MAX_FAMILY_TARGETS})"
    )
    p.add_argument("--layout", choices=LAYOUTS, default="uniform", help="where the targets are")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    p.add_argument("--name", help="the scenario's name (default: LAYOUT-MxT-seedK)")
    p.add_argument("-o", "--out", metavar="FILE", help="write the scenario here instead of stdout")
    p.set_defaults(func=cmd_scenario_generate)
