"""Sub-commands over harvest_core: presets, simulate, evaluate, policy init|inspect."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from harvest_cli.errors import EXIT_GATE_FAILED
from harvest_cli.output import print_json, write_atomic
from harvest_core.errors import HarvestError

SCENARIO_HELP = "a scenario JSON file, or preset:NAME (see `harvest presets`)"
DEFAULT_EPISODES = 100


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
    path = text.removeprefix("@")
    if path != "-" and not Path(path).is_file():
        raise HarvestError(
            f"{what} {value!r} is neither inline JSON (an object starts with '{{') nor a file that exists"
        )
    return _read_json(path, what)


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
    actions = parse_actions(_read_json(args.actions, "actions file"), scenario.n_agents)
    print_json(simulate(scenario, actions))
    return 0


def _labelled(bar: Any, attacks: list[str], epsilons: list[float], own: dict[str, Any] | None = None) -> Any:
    """Progress whose label names the condition running (evaluate reports one fraction over
    all conditions, in plan order, each an equal share)."""
    from harvest_core.evaluation.request import plan_conditions

    try:
        plan = plan_conditions(attacks, epsilons, own)
    except HarvestError:
        return bar  # evaluate raises the same error with its own message

    def progress(fraction: float) -> None:
        i = min(int(fraction * len(plan)), len(plan) - 1)
        bar.label = f"evaluate {plan[i].attack} eps {plan[i].epsilon:g} ({i + 1}/{len(plan)})"
        bar(fraction)

    return progress


def cmd_evaluate(args: argparse.Namespace) -> int:
    from harvest_core.policies.bundle import load_bundle
    from harvest_core.sim.scenario import load_scenario

    # What needs no torch first (files, presets, the gate, epsilons): a typo is reported in
    # a fraction of the seconds importing torch and the evaluator takes.
    scenario = load_scenario(args.scenario)
    request = evaluate_request(args)
    baseline = baseline_request(args, request, scenario) if args.baseline else None
    bundle = load_bundle(args.policy)  # imports torch, to hand the tensors over

    import torch

    from harvest_cli.progress import ProgressBar
    from harvest_core.allocation import buffers_kept
    from harvest_core.evaluation.evaluate import evaluate

    # One thread, as the workers use: the same request then gives the same bits from the CLI
    # and from the service (multi-threaded reductions may round differently).
    torch.set_num_threads(1)
    bar = ProgressBar("evaluate", enabled=not args.quiet)
    radius = radius_request(args)
    if args.estimate:
        return print_estimate(scenario, bundle, args, request, radius)
    reference = None
    from harvest_core.planning import check_time_limit

    check_time_limit(args.reference_time_limit, "--reference-time-limit")
    if args.reference:
        from harvest_core.planning.gap import plan_reference

        def reference(scenario):  # planned after the conditions, once; seeded like the report
            if not args.quiet:
                print(
                    f"evaluate: planning the reference (up to {args.reference_time_limit:g} CPU s)",
                    file=sys.stderr,
                    flush=True,
                )
            return plan_reference(scenario, time_limit=args.reference_time_limit, seed=request["seed"])

    with buffers_kept():  # this process is ours: freed buffers kept for reuse (harvest_core.allocation)
        report = evaluate(
            scenario,
            bundle,
            **request,
            progress=_labelled(bar, request["attacks"], request["epsilons"], request["attack_epsilons"]),
            reference=reference,
            radius=radius,
            baseline=baseline,
            certify_ect=args.certify_ect,
        )
    if args.junit:
        from harvest_core.evaluation.junit import junit_xml

        return emit_report(report, args, junit_xml(report))
    return emit_report(report, args)


def print_estimate(scenario: Any, bundle: Any, args: argparse.Namespace, request: dict[str, Any], radius: Any) -> int:
    """`evaluate --estimate`: the cost model's estimate of the run (harvest_core.evaluation.cost), not the run."""
    from harvest_core.evaluation.cost import estimate_request
    from harvest_core.evaluation.request import check_request, check_run

    episodes = request["episodes"]
    check_run(episodes, request["seed"])
    bundle.check_scenario(scenario)
    checked = check_request(
        request["attacks"],
        request["epsilons"],
        request["attack_settings"],
        request["gate"],
        bundle,
        radius,
        reference=args.reference,
        baseline=bool(args.baseline),
        attack_epsilons=request["attack_epsilons"],
        certify_ect=args.certify_ect,
    )
    found, _ = estimate_request(scenario, checked, bundle, episodes, reference=args.reference)
    print_json({"estimated_seconds": found.seconds, "parts": found.parts})
    return 0


def evaluate_request(args: argparse.Namespace) -> dict[str, Any]:
    """The request that `evaluate` and `remote evaluate` make of their arguments, parsed and
    checked alike: the keyword arguments of harvest_core's evaluate and of the client's
    create_evaluation (attacks, epsilons, episodes, seed, gate, attack_settings)."""
    gate = _json_arg(args.gate, "gate") if args.gate else None
    settings = _json_arg(args.attack_settings, "attack settings") if args.attack_settings else None
    if settings is not None and not isinstance(settings, dict):
        raise HarvestError('attack settings must be a JSON object such as {"pgd": {"steps": 20}}')
    if args.junit and gate is None:
        raise HarvestError("--junit writes the gate's checks: give --gate too")
    from harvest_core.evaluation.gate import parse_gate
    from harvest_core.evaluation.limits import check_epsilon_limits

    check_epsilon_limits(args.epsilon)
    if gate is not None:
        parse_gate(gate)  # evaluate checks it again; here, before torch is imported
    return {
        "attacks": args.attack,
        "epsilons": args.epsilon,
        "episodes": DEFAULT_EPISODES if args.episodes is None else args.episodes,
        "seed": 0 if args.seed is None else args.seed,
        "gate": gate,
        "attack_settings": settings,
        "attack_epsilons": _attack_epsilons(args),
    }


def radius_request(args: argparse.Namespace) -> dict[str, Any] | None:
    """The radius request (RadiusSpec as a dict) of --radius, --radius-max, --radius-tol, --radius-shift."""
    if args.radius is None:
        if args.radius_shift is not None:
            raise HarvestError("--radius-shift is the bound of the certified radius: give --radius ATTACK too")
        return None
    radius = {"attack": args.radius, "max_epsilon": args.radius_max, "tolerance": args.radius_tol}
    if args.radius_shift is not None:
        radius["max_shift"] = args.radius_shift
    return radius


def baseline_request(args: argparse.Namespace, request: dict[str, Any], scenario: Any) -> Any:
    """`evaluate --baseline REPORT.json`: the Baseline, and `request` made the baseline's
    (its seed, episodes, conditions and settings; anything given that differs is an error)."""
    from harvest_core.evaluation.baseline import baseline_of_report, request_of
    from harvest_core.sim.scenario import scenario_sha256

    base = baseline_of_report(_read_json(args.baseline, "baseline report"), args.baseline)
    request.update(
        request_of(
            base,
            scenario_sha256(scenario),
            attacks=args.attack,
            epsilons=args.epsilon,
            seed=args.seed,
            episodes=args.episodes,
            attack_settings=request["attack_settings"],
        )
    )
    return base


def _attack_epsilons(args: argparse.Namespace) -> dict[str, Any] | None:
    """--attack-epsilons: each attack's own epsilons, a JSON object of lists (or a file of one)."""
    if not args.attack_epsilons:
        return None
    own = _json_arg(args.attack_epsilons, "attack epsilons")
    if not isinstance(own, dict) or not all(isinstance(v, list) for v in own.values()):
        raise HarvestError('attack epsilons must be a JSON object of lists such as {"delay": [1, 2]}')
    return own


def emit_report(report: dict[str, Any], args: argparse.Namespace, junit: bytes | None = None) -> int:
    """What `evaluate` and `remote evaluate` do with a report: --no-trajectory, --out, stdout,
    --junit, --summary, and the exit status (0, or 1 with the failed checks on stderr when the
    gate failed)."""
    if args.no_trajectory:
        for condition in report["conditions"]:
            condition.pop("sample_trajectory", None)
    out, junit_path = args.out, args.junit
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    if out:
        write_atomic(out, text.encode())
    sys.stdout.write(text)
    if junit_path and junit is not None:
        write_atomic(junit_path, junit)
    if args.summary:
        from harvest_cli.report_commands import summary_table

        sys.stderr.write(summary_table(report))
    if report.get("gate") is not None and not report["gate"]["passed"]:
        print(
            "harvest: gate failed: " + "; ".join(c["message"] for c in report["gate"]["checks"] if not c["passed"]),
            file=sys.stderr,
        )
        return EXIT_GATE_FAILED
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


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    """The request and output options of `evaluate`, which `remote evaluate` shares."""
    p.add_argument("--scenario", required=True, help=SCENARIO_HELP)
    p.add_argument("--policy", required=True, help="policy bundle (.safetensors, SPEC §5)")
    p.add_argument(
        "--attack",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="attacks on the observation (uniform, learned, pgd, optimal, critic) and disruptions (action-uniform, "
        "action-optimal, delay, dropout, environment-uniform, environment-worst, failure); settings, defaults and "
        "what each epsilon means: `harvest attacks` (the nominal condition is always run)",
    )
    p.add_argument(
        "--epsilon",
        nargs="+",
        action="extend",
        type=float,
        default=[],
        metavar="E",
        help="budgets, e.g. 0.025 0.05 (each attack's meaning: an L-inf radius, steps of delay, a probability...)",
    )
    p.add_argument(
        "--attack-epsilons",
        metavar="JSON|FILE",
        help='an attack\'s own epsilons instead of --epsilon, e.g. \'{"delay": [1, 2], "failure": [0.5]}\'',
    )
    # None: not given (100 and 0, or the baseline's with --baseline).
    p.add_argument("--episodes", type=int, default=None, help="episodes per condition (default 100)")
    p.add_argument(
        "--seed", type=int, default=None, help="seed of every random draw, same seed, same report (default 0)"
    )
    p.add_argument(
        "--attack-settings", metavar="JSON|FILE", help='per-attack settings, e.g. \'{"pgd": {"steps": 20}}\''
    )
    p.add_argument(
        "--gate",
        metavar="JSON|FILE",
        help='gate: only the thresholds given apply, e.g. \'{"max_degradation": 0.1}\'; \'{"preset": "default"}\' is '
        "max_degradation 0.1 and min_completion_rate 0.95",
    )
    p.add_argument("--junit", metavar="FILE", help="write the gate's checks as JUnit XML (needs --gate)")
    p.add_argument("--out", metavar="FILE", help="also write the report here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument(
        "--summary",
        action="store_true",
        help="also print the attack x epsilon table on stderr (also: `harvest report summary FILE`)",
    )
    p.add_argument(
        "--no-trajectory", action="store_true", help="leave out each condition's sample_trajectory (smaller reports)"
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help="add the report's reference block: lower bound, best known ECT (a `harvest plan` run; a server plans once "
        "per scenario and caches it), optimality gap",
    )
    p.add_argument(
        "--certify-ect",
        action="store_true",
        help="add the certified worst-case ECT (SPEC §6c): a proved upper bound per condition, the brackets "
        "[strongest attack, certified] per epsilon and the certified completion radius",
    )
    p.add_argument(
        "--radius",
        metavar="ATTACK",
        help="also bisect epsilon for the largest at which the gate (--gate, or preset default) still passes under "
        "ATTACK: the report's robustness_radius",
    )
    p.add_argument("--radius-max", type=float, default=0.2, metavar="E", help="upper end of the radius search")
    p.add_argument(
        "--radius-tol",
        type=float,
        default=0.005,
        metavar="T",
        help="stop the bisection when the bracket is this narrow",
    )
    p.add_argument(
        "--radius-shift",
        type=float,
        metavar="S",
        help="action-shift bound for the certified radius (default: the gate's max_certified_action_shift)",
    )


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

    p = subparsers.add_parser(
        "evaluate",
        help="evaluate a policy under perturbations; prints the report JSON",
        formatter_class=fmt,
        description="Runs the deterministic mean-action policy on every episode under the nominal condition and under "
        "every --attack at every --epsilon (SPEC §6-7). The report JSON goes to stdout (and --out); progress "
        "goes to stderr. Exit status: 0 ok (gate passed), 1 gate failed, 2 error.",
    )
    add_evaluate_arguments(p)
    p.add_argument(
        "--reference-time-limit",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="CPU seconds for the reference plan, and again for its proved bound",
    )
    p.add_argument(
        "--baseline",
        metavar="REPORT.json",
        help="champion against challenger: evaluate on this earlier report's scenario, seed, episodes and "
        "conditions, and add the report's baseline block (both columns, the deltas) for the gate's "
        "max_relative_increase and max_worse_conditions",
    )
    p.add_argument(
        "--estimate",
        action="store_true",
        help="print the cost model's estimate of this run (CPU seconds, by part) as JSON instead of running it",
    )
    p.set_defaults(func=cmd_evaluate)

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
