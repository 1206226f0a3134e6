"""The request options of `evaluate`, shared with `remote evaluate`: the arguments, and the
request (keyword arguments of harvest_core's evaluate and of the client's create_evaluation)
parsed from them."""

from __future__ import annotations

import argparse
from typing import Any

from harvest_cli.inputs import SCENARIO_HELP, json_arg, read_json
from harvest_core.errors import HarvestError

DEFAULT_EPISODES = 100


def evaluate_request(args: argparse.Namespace) -> dict[str, Any]:
    """The request that `evaluate` and `remote evaluate` make of their arguments, parsed and
    checked alike: the keyword arguments of harvest_core's evaluate and of the client's
    create_evaluation (attacks, epsilons, episodes, seed, gate, attack_settings)."""
    gate = json_arg(args.gate, "gate") if args.gate else None
    settings = json_arg(args.attack_settings, "attack settings") if args.attack_settings else None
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

    base = baseline_of_report(read_json(args.baseline, "baseline report"), args.baseline)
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
    own = json_arg(args.attack_epsilons, "attack epsilons")
    if not isinstance(own, dict) or not all(isinstance(v, list) for v in own.values()):
        raise HarvestError('attack epsilons must be a JSON object of lists such as {"delay": [1, 2]}')
    return own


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
    p.add_argument(
        "--episodes-csv",
        metavar="FILE",
        help="also write every condition's per-episode outcomes here as CSV (attack, epsilon, episode, ect, "
        "completed, steps, hover_time, travel_time); the report keeps only their summaries",
    )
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
