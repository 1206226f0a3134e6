"""`harvest remote evaluate`: the local `harvest evaluate`, run by a harvest server.

It takes the same options (plus --url, and the token from HARVEST_TOKEN), prints the same
report, writes the same --out and --junit files and exits the same way: 0 (gate passed, or no
gate), 1 (gate failed), 2 (any error, including a job that failed or was cancelled). The policy
and a scenario file are uploaded once: a second run with the same bytes re-uses them
(content-addressed), so a CI job re-run does not pile up copies.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError

TOKEN_VARIABLE = "HARVEST_TOKEN"


def register(subparsers: Any) -> None:
    from harvest_cli.core_commands import add_evaluate_arguments

    remote = subparsers.add_parser("remote", help="run commands on a harvest server (for CI gates)")
    actions = remote.add_subparsers(dest="remote_command", metavar="ACTION", required=True)
    p = actions.add_parser(
        "evaluate",
        help="evaluate on a server: the local `evaluate`'s report, JUnit and exit status",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Upload the policy (once per content), submit, wait with progress on stderr, then print "
        "the report JSON and write --out/--junit exactly as `harvest evaluate` does. The token comes from "
        f"${TOKEN_VARIABLE}. Exit status: 0 ok (gate passed), 1 gate failed, 2 error (including a failed or "
        "cancelled job).",
    )
    p.add_argument(
        "--url",
        default=os.environ.get("HARVEST_URL", "http://127.0.0.1:8000"),
        help="the server (default $HARVEST_URL)",
    )
    p.add_argument(
        "--timeout", type=float, default=3600.0, help="seconds to wait for the job before giving up (the job goes on)"
    )
    p.add_argument("--idempotency-key", help="reuse a key to pick up the job of an earlier, interrupted run")
    add_evaluate_arguments(p)
    p.set_defaults(func=cmd_remote_evaluate)


def cmd_remote_evaluate(args: argparse.Namespace) -> int:
    from harvest_cli.core_commands import emit_report, evaluate_request
    from harvest_client import HarvestClient, HarvestClientError

    token = os.environ.get(TOKEN_VARIABLE, "").strip()
    if not token:
        raise HarvestError(f"set {TOKEN_VARIABLE} to an API key (from `harvest apikey create --name NAME`)")
    request = evaluate_request(args)
    policy_bytes = _read(args.policy, "policy bundle")
    try:
        with HarvestClient(args.url, token) as api:
            scenario = _scenario_ref(api, args.scenario)
            policy, uploaded = api.ensure_policy(policy_bytes, Path(args.policy).name)
            _note(args, f"policy {policy.id} ({'uploaded' if uploaded else 're-used'}, sha256 {policy.sha256[:12]})")
            job = api.create_evaluation(scenario, policy.id, **request, idempotency_key=args.idempotency_key)
            _note(args, f"evaluation {job.id} {job.status.value}")
            done = api.wait(job.id, timeout=args.timeout, on_progress=_progress(args))
            if done.status.value != "succeeded" or done.result is None:
                why = f": {done.error}" if done.error else ""
                raise HarvestError(f"evaluation {done.id} {done.status.value}{why}")
            report = done.result.model_dump(mode="json")
            junit = api.get_junit(done.id) if args.junit else None
    except HarvestClientError as exc:
        raise HarvestError(f"{args.url}: {exc}") from None
    return emit_report(report, args, junit)


def _scenario_ref(api: Any, scenario: str) -> str:
    """preset:NAME as it is; a file becomes this token's scenario with the same content (the
    server's sha256 is over the validated scenario's canonical JSON), uploaded if new."""
    from harvest_core.sim.scenario import PRESET_PREFIX, load_scenario, scenario_sha256

    if scenario.startswith(PRESET_PREFIX):
        return scenario
    parsed = load_scenario(scenario)  # a bad file is the same one-line error as locally
    found = api.find_scenario(scenario_sha256(parsed))
    return found.id if found is not None else api.create_scenario(parsed).id


def _read(path: str, what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise HarvestError(f"cannot read {what} {path!r}: {exc.strerror or exc}") from None


def _note(args: argparse.Namespace, line: str) -> None:
    if not args.quiet:
        print(f"harvest: {line}", file=sys.stderr, flush=True)


def _progress(args: argparse.Namespace) -> Any:
    from harvest_cli.progress import ProgressBar

    bar = ProgressBar("evaluate", enabled=not args.quiet)

    def show(job: Any) -> None:
        if job.status.value in ("running", "succeeded"):
            bar(job.progress)

    return show
