"""`harvest evaluate`: run the evaluation here and write the report (its options and request:
harvest_cli.evaluate_options), and what `remote evaluate` shares of its output (emit_report)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from harvest_cli.errors import EXIT_GATE_FAILED
from harvest_cli.evaluate_options import add_evaluate_arguments, baseline_request, evaluate_request, radius_request
from harvest_cli.output import print_json, write_atomic
from harvest_core.errors import HarvestError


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
    from threadpoolctl import threadpool_limits

    from harvest_cli.progress import ProgressBar
    from harvest_core.allocation import buffers_kept
    from harvest_core.evaluation.evaluate import evaluate

    # One thread, torch's and BLAS's, as the workers use: the same request then gives the same
    # bits from the CLI and from the service (multi-threaded reductions may round differently).
    torch.set_num_threads(1)
    threadpool_limits(limits=1, user_api="blas")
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

    tables: list[Any] = []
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
            on_episodes=tables.append if args.episodes_csv else None,
        )
    if args.episodes_csv:
        from harvest_core.evaluation.episodes import episodes_csv

        write_atomic(args.episodes_csv, episodes_csv(tables).encode())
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


def register_evaluate(subparsers: argparse._SubParsersAction, fmt: type[argparse.HelpFormatter]) -> None:
    """Add `evaluate` to the sub-commands (harvest_cli.core_commands.register, in its place)."""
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
