"""Sub-commands over harvest_core: presets, simulate, evaluate, policy init|inspect."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError

SCENARIO_HELP = "a scenario JSON file, or preset:NAME (see `harvest presets`)"
EXIT_GATE_FAILED = 1


def _read_json(path: str, what: str) -> Any:
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise HarvestError(f"cannot read {what} {path!r}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise HarvestError(f"{what} {path!r} is not UTF-8 text (JSON expected)") from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise HarvestError(f"{what} {path!r} is not valid JSON: {exc}") from None


def _json_arg(value: str, what: str) -> Any:
    """Inline JSON, or @FILE / a path to a JSON file."""
    text = value.strip()
    if text.startswith(("{", "[")):
        try:
            return json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise HarvestError(f"{what} is not valid JSON: {exc}") from None
    return _read_json(text.removeprefix("@"), what)


def _write_atomic(path: str, data: bytes) -> None:
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, target)
    except OSError as exc:
        raise HarvestError(f"cannot write {path!r}: {exc.strerror or exc}") from None


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")


def cmd_presets(args: argparse.Namespace) -> int:
    from harvest_core.scenario import PRESETS

    if args.json:
        _print_json({name: s.model_dump(mode="json") for name, s in PRESETS.items()})
        return 0
    for name, s in PRESETS.items():
        print(f"preset:{name:18s} {s.n_agents} agents, {s.n_targets} targets, max_steps {s.max_steps}, height {s.height}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from harvest_core.scenario import load_scenario
    from harvest_core.simulate import parse_actions, simulate

    scenario = load_scenario(args.scenario)
    actions = parse_actions(_read_json(args.actions, "actions file"), scenario.n_agents)
    _print_json(simulate(scenario, actions))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    import torch

    from harvest_cli.progress import ProgressBar
    from harvest_core.bundle import load_bundle
    from harvest_core.evaluate import evaluate
    from harvest_core.scenario import load_scenario

    # One thread, as the workers use: the same request then gives the same bits from the CLI
    # and from the service (multi-threaded reductions may round differently).
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    bundle = load_bundle(args.policy)
    gate = _json_arg(args.gate, "gate") if args.gate else None
    settings = _json_arg(args.attack_settings, "attack settings") if args.attack_settings else None
    if settings is not None and not isinstance(settings, dict):
        raise HarvestError('attack settings must be a JSON object such as {"pgd": {"steps": 20}}')
    if args.junit and gate is None:
        raise HarvestError("--junit writes the gate's checks: give --gate too")
    radius = None
    if args.radius is not None:
        radius = {"attack": args.radius, "max_epsilon": args.radius_max, "tolerance": args.radius_tol}
        if args.radius_shift is not None:
            radius["max_shift"] = args.radius_shift
    elif args.radius_shift is not None:
        raise HarvestError("--radius-shift is the bound of the certified radius: give --radius ATTACK too")
    bar = ProgressBar("evaluate", enabled=not args.quiet)
    report = evaluate(scenario, bundle, attacks=args.attack, epsilons=args.epsilon, episodes=args.episodes, seed=args.seed, gate=gate, attack_settings=settings, radius=radius, progress=bar)
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    if args.out:
        _write_atomic(args.out, text.encode())
    sys.stdout.write(text)
    if args.junit:
        from harvest_cli.junit import write_junit

        write_junit(report, args.junit)
    if report.get("gate") is not None and not report["gate"]["passed"]:
        print("harvest: gate failed: " + "; ".join(c["message"] for c in report["gate"]["checks"] if not c["passed"]), file=sys.stderr)
        return EXIT_GATE_FAILED
    return 0


def cmd_policy_init(args: argparse.Namespace) -> int:
    from harvest_core.policy import init_network
    from harvest_core.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if not 0 <= len(args.hidden) <= 16 or any(not 1 <= h <= 4096 for h in args.hidden):
        raise HarvestError("--hidden takes at most 16 layer sizes, each between 1 and 4096")
    net = init_network(scenario, hidden=args.hidden, activation=args.activation, action_head=args.action_head, seed=args.seed)
    bundle, data = net.to_bundle()
    _write_atomic(args.out, data)
    print(json.dumps({"out": args.out, "sha256": bundle.sha256, "manifest": bundle.manifest.model_dump()}))
    return 0


def cmd_policy_inspect(args: argparse.Namespace) -> int:
    from harvest_core.bundle import load_bundle

    bundle = load_bundle(args.policy)
    _print_json({
        "sha256": bundle.sha256,
        "manifest": bundle.manifest.model_dump(),
        "tensors": {name: {"shape": shape, "dtype": bundle.dtypes[name]} for name, shape in bundle.shapes().items()},
        "metadata": bundle.metadata,
    })
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = subparsers.add_parser("presets", help="list the built-in scenarios", formatter_class=fmt)
    p.add_argument("--json", action="store_true", help="print every preset's full scenario JSON")
    p.set_defaults(func=cmd_presets)

    p = subparsers.add_parser("simulate", help="replay fixed actions and print the ECT accounting", formatter_class=fmt,
                              description="Replay [[[rho, alpha] per agent] per step]; steps beyond the list hover (rho = 0); stops when done. Prints JSON: steps, completed, ect, hover_time, travel_time, target_completion_times, target_estimated, and per-step collected and positions (N+1 rows).")
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument("--actions", required=True, help="JSON file of actions (- for stdin)")
    p.set_defaults(func=cmd_simulate)

    p = subparsers.add_parser("evaluate", help="evaluate a policy under perturbations; prints the report JSON", formatter_class=fmt,
                              description="Runs the deterministic mean-action policy on every episode under the nominal condition and under every --attack at every --epsilon (SPEC §6-7). The report JSON goes to stdout (and --out); progress goes to stderr. Exit status: 0 ok (gate passed), 1 gate failed, 2 error.")
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument("--policy", required=True, help="policy bundle (.safetensors, SPEC §5)")
    p.add_argument("--attack", nargs="+", action="extend", default=[], metavar="NAME", help="attacks: uniform, learned, pgd, optimal, critic (the nominal condition is always run)")
    p.add_argument("--epsilon", nargs="+", action="extend", type=float, default=[], metavar="E", help="L-inf budgets, e.g. 0.025 0.05")
    p.add_argument("--episodes", type=int, default=100, help="episodes per condition")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (same seed, same report)")
    p.add_argument("--attack-settings", metavar="JSON|FILE", help='per-attack settings, e.g. \'{"pgd": {"steps": 20}}\'')
    p.add_argument("--gate", metavar="JSON|FILE", help='gate, e.g. \'{"max_degradation": 0.1, "min_completion_rate": 0.95}\'')
    p.add_argument("--radius", metavar="ATTACK", help="also bisect epsilon for the largest at which the gate (--gate, or the default) still passes under ATTACK: the report's robustness_radius")
    p.add_argument("--radius-max", type=float, default=0.2, metavar="E", help="upper end of the radius search")
    p.add_argument("--radius-tol", type=float, default=0.005, metavar="T", help="stop the bisection when the bracket is this narrow")
    p.add_argument("--radius-shift", type=float, metavar="S", help="action-shift bound for the certified radius (default: the gate's max_certified_action_shift)")
    p.add_argument("--junit", metavar="FILE", help="write the gate's checks as JUnit XML (needs --gate)")
    p.add_argument("--out", metavar="FILE", help="also write the report here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_evaluate)

    policy = subparsers.add_parser("policy", help="create or inspect policy bundles")
    psub = policy.add_subparsers(dest="policy_command", metavar="SUBCOMMAND")
    p = psub.add_parser("init", help="write a randomly initialised, valid bundle", formatter_class=fmt)
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument("--hidden", nargs="+", type=int, default=[64, 64], help="hidden layer sizes")
    p.add_argument("--activation", choices=["tanh", "relu"], default="tanh")
    p.add_argument("--action-head", choices=["polar_clip", "unit_squash"], default="polar_clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="where to write the .safetensors file")
    p.set_defaults(func=cmd_policy_init)
    p = psub.add_parser("inspect", help="validate a bundle and print its manifest and tensor shapes")
    p.add_argument("policy", help="policy bundle (.safetensors)")
    p.set_defaults(func=cmd_policy_inspect)
