"""`harvest remote evaluate`: the local `harvest evaluate`, run by a harvest server; and
`remote status|cancel|list|download` for the jobs it leaves behind.

It takes the same options (plus --url, and the token from HARVEST_TOKEN), prints the same
report, writes the same --out and --junit files and exits the same way: 0 (gate passed, or no
gate), 1 (gate failed), 2 (any error, including a job that failed or was cancelled). The policy
and a scenario file are uploaded once: a second run with the same bytes re-uses them
(content-addressed), so a CI job re-run does not pile up copies.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError

TOKEN_VARIABLE = "HARVEST_TOKEN"


def _url_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--url",
        default=os.environ.get("HARVEST_URL", "http://127.0.0.1:8000"),
        help="the server (default $HARVEST_URL)",
    )


def register(subparsers: Any) -> None:
    from harvest_cli.evaluate_options import add_evaluate_arguments
    from harvest_cli.tags import add_tag_argument

    fmt = argparse.ArgumentDefaultsHelpFormatter
    remote = subparsers.add_parser("remote", help="run commands on a harvest server (for CI gates)")
    actions = remote.add_subparsers(dest="remote_command", metavar="ACTION", required=True)
    p = actions.add_parser(
        "evaluate",
        help="evaluate on a server: the local `evaluate`'s report, JUnit and exit status",
        formatter_class=fmt,
        description="Upload the policy (once per content), submit, wait with progress on stderr, then print "
        "the report JSON and write --out/--junit exactly as `harvest evaluate` does. The token comes from "
        f"${TOKEN_VARIABLE}. Exit status: 0 ok (gate passed), 1 gate failed, 2 error (including a failed or "
        "cancelled job, and a timeout).",
    )
    _url_argument(p)
    p.add_argument(
        "--timeout",
        type=float,
        default=3600.0,
        help="seconds to wait for the job; then it is cancelled (unless --leave-running)",
    )
    p.add_argument(
        "--leave-running", action="store_true", help="on --timeout, leave the job running (its id is printed)"
    )
    p.add_argument("--idempotency-key", help="reuse a key to pick up the job of an earlier, interrupted run")
    add_evaluate_arguments(p)
    add_tag_argument(p)
    p.add_argument(
        "--baseline",
        metavar="EVALUATION_ID",
        help="champion against challenger: a succeeded evaluation on the server; run on its scenario, seed, episodes "
        "and conditions, for the gate's max_relative_increase and max_worse_conditions",
    )
    p.add_argument(
        "--estimate",
        action="store_true",
        help="print the server's estimate of this run (CPU seconds, by part; POST /v1/evaluations/check) instead of "
        "submitting it",
    )
    p.set_defaults(func=cmd_remote_evaluate)

    p = actions.add_parser("status", help="one evaluation's status, progress and verdict (JSON)", formatter_class=fmt)
    _url_argument(p)
    p.add_argument("evaluation", help="evaluation id")
    p.set_defaults(func=cmd_remote_status)
    p = actions.add_parser("cancel", help="cancel an evaluation", formatter_class=fmt)
    _url_argument(p)
    p.add_argument("evaluation", help="evaluation id")
    p.set_defaults(func=cmd_remote_cancel)
    p = actions.add_parser("list", help="this key's evaluations, newest first (one line each)", formatter_class=fmt)
    _url_argument(p)
    p.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    p.add_argument("--policy", metavar="POLICY_ID", help="only this policy's evaluations")
    p.add_argument("--limit", type=int, default=20, help="at most this many")
    p.set_defaults(func=cmd_remote_list)
    p = actions.add_parser(
        "download", help="a succeeded evaluation's report (stdout or --out) and JUnit file", formatter_class=fmt
    )
    _url_argument(p)
    p.add_argument("evaluation", help="evaluation id")
    p.add_argument("--out", metavar="FILE", help="write the report here instead of stdout")
    p.add_argument("--junit", metavar="FILE", help="also write the gate's checks as JUnit XML")
    p.add_argument("--episodes-csv", metavar="FILE", help="also write the per-episode outcomes as CSV")
    p.set_defaults(func=cmd_remote_download)


def _token() -> str:
    token = os.environ.get(TOKEN_VARIABLE, "").strip()
    if not token:
        raise HarvestError(f"set {TOKEN_VARIABLE} to an API key (from `harvest apikey create --name NAME`)")
    return token


def cmd_remote_evaluate(args: argparse.Namespace) -> int:
    from harvest_cli.evaluate_command import emit_report
    from harvest_cli.evaluate_options import evaluate_request, radius_request
    from harvest_cli.tags import parse_tags
    from harvest_client import HarvestClient, HarvestClientError
    from harvest_client.errors import WaitTimeout

    token = _token()
    tags = parse_tags(args.tag)
    request = evaluate_request(args)
    if args.baseline:  # not given: the baseline's, which the server fills in
        request["episodes"], request["seed"] = args.episodes, args.seed
    request.update(
        reference=args.reference, radius=radius_request(args), baseline=args.baseline, certify_ect=args.certify_ect
    )
    policy_bytes = _read(args.policy, "policy bundle")
    try:
        with HarvestClient(args.url, token) as api:
            scenario = _scenario_ref(api, args.scenario)
            # The server's checks before anything is uploaded: a typo costs no upload.
            api.check_evaluation(scenario, "", **request)
            policy, uploaded = api.ensure_policy(policy_bytes, Path(args.policy).name, **tags)
            tagged = "".join(f", {k} {v}" for k, v in tags.items())
            _note(
                args,
                f"policy {policy.id} ({'uploaded' if uploaded else 're-used'}, sha256 {policy.sha256[:12]}{tagged})",
            )
            if args.estimate:
                checked = api.check_evaluation(scenario, policy.id, **request)
                print(json.dumps({"estimated_seconds": checked.estimated_seconds, "parts": checked.parts}, indent=2))
                return 0
            job = api.create_evaluation(scenario, policy.id, **request, idempotency_key=args.idempotency_key)
            _note(args, f"evaluation {job.id} {job.status.value}")
            try:
                done = api.wait(job.id, timeout=args.timeout, on_progress=_progress(args))
            except WaitTimeout as exc:
                if args.leave_running:
                    raise HarvestError(
                        f"{exc}; left running (--leave-running): `harvest remote status {job.id}`, then "
                        f"`harvest remote download {job.id}`"
                    ) from None
                api.cancel_evaluation(job.id)
                raise HarvestError(f"{exc}; cancelled it (--leave-running keeps it running)") from None
            if done.status.value != "succeeded" or done.result is None:
                why = f": {done.error}" if done.error else ""
                raise HarvestError(f"evaluation {done.id} {done.status.value}{why}")
            report = done.result.model_dump(mode="json")
            junit = api.get_junit(done.id) if args.junit else None
            episodes = api.get_episodes_csv(done.id) if args.episodes_csv else None
    except HarvestClientError as exc:
        raise HarvestError(f"{args.url}: {exc}") from None
    if episodes is not None:
        from harvest_cli.output import write_atomic

        write_atomic(args.episodes_csv, episodes.encode())
    return emit_report(report, args, junit)


def _client_call(args: argparse.Namespace, call: Any) -> Any:
    from harvest_client import HarvestClient, HarvestClientError

    try:
        with HarvestClient(args.url, _token()) as api:
            return call(api)
    except HarvestClientError as exc:
        raise HarvestError(f"{args.url}: {exc}") from None


def _summary_json(job: Any) -> str:
    fields = ("id", "status", "progress", "verdict", "error", "scenario", "policy", "eta_seconds", "created_at")
    return json.dumps({name: getattr(job, name) for name in fields}, default=str)


def cmd_remote_status(args: argparse.Namespace) -> int:
    job = _client_call(args, lambda api: api.get_evaluation(args.evaluation))
    print(_summary_json(job))
    return 0


def cmd_remote_cancel(args: argparse.Namespace) -> int:
    job = _client_call(args, lambda api: api.cancel_evaluation(args.evaluation))
    print(_summary_json(job))
    return 0


def cmd_remote_list(args: argparse.Namespace) -> int:
    if not 1 <= args.limit <= 200:
        raise HarvestError("--limit must be between 1 and 200")
    page = _client_call(
        args, lambda api: api.list_evaluations(status=args.status, policy=args.policy, limit=args.limit)
    )
    for job in page.items:
        print(
            f"{job.id}  {job.status.value:9s}  {job.verdict:6s}  {job.created_at:%Y-%m-%d %H:%M}  {job.scenario}  "
            f"{job.policy}  attacks {','.join(job.attacks) or '-'}"
        )
    return 0


def cmd_remote_download(args: argparse.Namespace) -> int:
    from harvest_cli.output import write_atomic

    def fetch(api: Any) -> tuple[Any, bytes | None]:
        job = api.get_evaluation(args.evaluation)
        if job.result is None:
            raise HarvestError(f"evaluation {job.id} is {job.status.value}: no report to download yet")
        junit = api.get_junit(job.id) if args.junit and job.result.gate is not None else None
        episodes = api.get_episodes_csv(job.id) if args.episodes_csv else None
        return job, junit, episodes

    job, junit, episodes = _client_call(args, fetch)
    if args.junit and junit is None:
        raise HarvestError(f"evaluation {job.id} has no gate: no JUnit file to write")
    text = job.result.model_dump_json(indent=2) + "\n"
    if args.out:
        write_atomic(args.out, text.encode())
    else:
        sys.stdout.write(text)
    if junit is not None:
        write_atomic(args.junit, junit)
    if episodes is not None:
        write_atomic(args.episodes_csv, episodes.encode())
    return 0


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
