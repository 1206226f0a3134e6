"""The schemathesis campaign of issues 12 and 28 against `harvest serve` (the API and its
workers, on loopback), `--checks all`, a fixed seed, printing one JSON object of figures:
requests by status, 5xx, every failing check by code (ST202 "valid data rejected" among them),
and the refusals that a rule of the document's `x-harvest-rules` explained (benchmarks/
fuzz_hooks.py drops exactly those ST202; service/openapi_rules.py lists the rules).

    nice -n 15 .venv/bin/python benchmarks/fuzz_campaign.py --examples 1000 --workdir /tmp/fuzz-sqlite
    nice -n 15 .venv/bin/python benchmarks/fuzz_campaign.py --examples 1000 --workdir /tmp/fuzz-pg \\
        --database postgresql+psycopg://postgres@127.0.0.1:5432/harvest_fuzz

A PostgreSQL database must exist (`createdb harvest_fuzz`); the campaign migrates it.
benchmarks/reliability.py runs the same campaign as its `fuzz` phase.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from serve_stack import REPO, Serve


def schemathesis_command(
    base: str, token: str, examples: int, seed: int, report: Path, max_time: int | None = None
) -> list[str]:
    """The schemathesis CLI run of the campaign (`/metrics` needs its own token: left out);
    with `max_time`, fuzzing and stateful testing repeat until that many seconds are spent."""
    return [
        sys.executable,
        "-m",
        "schemathesis.cli",
        "run",
        f"{base}/openapi.json",
        "--checks",
        "all",
        "-H",
        f"Authorization: Bearer {token}",
        "--max-examples",
        str(examples),
        "--seed",
        str(seed),
        "--exclude-path",
        "/metrics",
        "--request-timeout",
        "30",
        "--report",
        "ndjson",
        "--report-ndjson-path",
        str(report),
        *(["--max-time", str(max_time)] if max_time else []),
    ]


def read_report(report: Path) -> dict[str, Any]:
    """Responses by status and failing checks by code (every failing case, then the distinct
    (code, operation) pairs) from schemathesis's NDJSON report."""
    statuses: collections.Counter[str] = collections.Counter()
    failures: collections.Counter[str] = collections.Counter()
    distinct: set[tuple[str, str]] = set()
    for line in report.read_text().splitlines() if report.exists() else []:
        recorder = (json.loads(line).get("ScenarioFinished") or {}).get("recorder") or {}
        for interaction in (recorder.get("interactions") or {}).values():
            statuses[str((interaction.get("response") or {}).get("status_code", "none"))] += 1
        for checks in (recorder.get("checks") or {}).values():
            for check in checks:
                if check.get("status") == "failure":
                    failure = (check.get("failure_info") or {}).get("failure") or {}
                    code = failure.get("code") or check.get("name", "?")
                    failures[code] += 1
                    distinct.add((code, failure.get("operation", "?")))
    return {
        "requests": sum(statuses.values()),
        "responses_by_status": dict(sorted(statuses.items())),
        "five_xx": sum(n for s, n in statuses.items() if s.startswith("5")),
        "failing_checks_by_code": dict(sorted(failures.items())),
        "distinct_failures": sorted(f"{code} {op}" for code, op in distinct),
    }


def run_campaign(
    serve: Serve, token: str, examples: int, seed: int = 12, log: Path | None = None, max_time: int | None = None
) -> dict[str, Any]:
    """schemathesis against `serve` (started), with the rules' hooks; the campaign's figures.

    Args:
        serve: the running `harvest serve`.
        token: an API key of it.
        examples: schemathesis's --max-examples (per operation and phase).
        seed: schemathesis's --seed.
        log: where to write schemathesis's own account of the run (None: nowhere).
        max_time: schemathesis's --max-time, seconds (None: the examples bound the run).

    Returns:
        The figures: seconds, exit code, requests by status, failing checks, rules that explained
        refusals, and the tail of schemathesis's summary."""
    report, rules_log = serve.workdir / "schemathesis.ndjson", serve.workdir / "rules.ndjson"
    rules_log.unlink(missing_ok=True)
    env = {
        **os.environ,
        "SCHEMATHESIS_HOOKS": "fuzz_hooks",
        "HARVEST_FUZZ_RULES_LOG": str(rules_log),
        "PYTHONPATH": os.pathsep.join([str(REPO / "benchmarks"), str(REPO)]),
    }
    started = time.monotonic()
    run = subprocess.run(
        schemathesis_command(serve.base, token, examples, seed, report, max_time),
        capture_output=True,
        text=True,
        timeout=6 * 3600,
        cwd=serve.workdir,
        env=env,
    )
    if log is not None:
        log.write_text(run.stdout + run.stderr)
    explained = collections.Counter(
        json.loads(line)["rule"] for line in (rules_log.read_text().splitlines() if rules_log.exists() else [])
    )
    tail = run.stdout.split("SUMMARY", 1)[-1].strip().splitlines()
    return {
        "seconds": round(time.monotonic() - started, 1),
        "exit_code": run.returncode,
        "examples": examples,
        "max_time": max_time,
        "seed": seed,
        **read_report(report),
        "refusals_explained_by_rule": dict(explained.most_common()),
        "summary": [line.strip() for line in tail if line.strip()][:40],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", default=None, help="a postgresql+psycopg:// URL (default: SQLite in workdir)")
    parser.add_argument("--examples", type=int, default=150, help="schemathesis --max-examples")
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--max-time", type=int, default=None, help="schemathesis --max-time, seconds")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the server's files here (default: a temp dir)")
    parser.add_argument("--log", type=Path, default=None, help="write schemathesis's output here")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    with tempfile.TemporaryDirectory(prefix="harvest-fuzz-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        serve = Serve(workdir, args.database, workers=2)
        serve.cli("db", "upgrade")
        token = serve.cli("apikey", "create", "--name", "fuzz").strip()
        serve.start()
        try:
            figures = {"database": "postgresql" if args.database else "sqlite", "load_before": os.getloadavg()}
            figures |= run_campaign(serve, token, args.examples, args.seed, args.log, args.max_time)
            figures["requests_in_server_log"] = sum(
                p.read_text(errors="replace").count('HTTP/1.1" ') for p in workdir.glob("serve-*.log")
            )
            figures["load_after"] = os.getloadavg()
            logs = "".join(p.read_text(errors="replace") for p in workdir.glob("serve-*.log"))
            figures["tracebacks_in_logs"] = logs.count("Traceback")
        finally:
            serve.stop()
    print(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
