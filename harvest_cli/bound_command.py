"""`harvest bound` (SPEC v3 §4, §8): the proved lower bound on the ECT of any plan or policy,
printed as JSON `{"lower_bound", "simple_lower_bound", "method", "certificate", ...}`; the
certificate is re-checked before it is printed (`harvest_core.verify.bound_certificate`).
Progress goes to stderr, one line per horizon tried, so stdout stays clean JSON."""

from __future__ import annotations

import argparse
import time

from harvest_cli.core_commands import SCENARIO_HELP
from harvest_cli.plan_commands import _emit, _positive, _say
from harvest_core.errors import HarvestError


def cmd_bound(args: argparse.Namespace) -> int:
    from harvest_core.sim.scenario import load_scenario
    from harvest_core.verify.bound_certificate import CertificateError, verify_certificate
    from harvest_core.verify.lower_bound import proved_lower_bound

    scenario = load_scenario(args.scenario)
    started = time.monotonic()
    found = proved_lower_bound(scenario, time_limit=args.time_limit, upper=args.upper, progress=_say(args.quiet))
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
        type=_positive,
        default=None,
        metavar="ECT",
        help="an ECT known to be achievable (e.g. the best plan's): the search stops there",
    )
    p.add_argument("--out", metavar="FILE", help="also write the JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_bound)
