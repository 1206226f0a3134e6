"""One sweep across workers (issue 15 item 5): a 16-condition sweep (nominal + an attack, uniform
by default, at 15 epsilons) run by worker processes on one database, three ways, each timed
from submission to the report (the median of --repeat interleaved runs), printing one JSON
object of figures (docs/benchmarks.md has a run's output):

- whole: 1 worker, the default settings: the automatic rule (workers.sweep.parts_of) runs the
  sweep whole, since only one worker is live;
- fanout-1: 1 worker, the sweep split into 15 tasks and assembled (HARVEST_FANOUT_MIN_CONDITIONS=2);
- fanout-2: 2 workers sharing the 15 tasks (the same override);
- auto-2: 2 workers, the default settings: split only if the cost model's estimate (given to
  the job as the service does) is at least HARVEST_FANOUT_MIN_TASK_SECONDS (2) a task.

Each job is submitted with the cost model's estimate; "split" tells which ways were split.
It exits 1 unless the four reports are byte-identical, or a way was split otherwise than its
settings say.

    .venv/bin/python benchmarks/sweep_fanout.py                  # SQLite in a temp dir
    .venv/bin/python benchmarks/sweep_fanout.py --episodes 2000 --database postgresql+psycopg://postgres@127.0.0.1:5432/test

Wall times depend on free cores: 2 workers need 2 idle ones to approach 2x.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
POLICY = REPO / "policies" / "paper-4-targets.safetensors"
OWNER = "bench"


def _run(
    url: str, payload: Any, estimate: float, workers: int, fanout: int, timeout: float
) -> tuple[float, dict[str, Any], bool]:
    """(wall seconds, the report, whether the sweep was split) of one way."""
    from harvest_store.db import Database
    from workers.jobs import JobStatus
    from workers.store import JobStore

    store = JobStore(Database(url))
    env = {
        **os.environ,
        "HARVEST_DATABASE_URL": url,
        "HARVEST_FANOUT_MIN_CONDITIONS": str(fanout),
        "HARVEST_POLL_SECONDS": "0.05",
        "PYTHONPATH": str(REPO),
    }
    procs = [
        subprocess.Popen([sys.executable, "-m", "workers"], env=env, cwd=REPO, stderr=subprocess.DEVNULL)
        for _ in range(workers)
    ]
    try:
        deadline = time.monotonic() + 120
        while store.registry.live(within_seconds=30) < workers:  # started (torch imported) before the clock
            if time.monotonic() > deadline:
                raise SystemExit("the workers did not start")
            time.sleep(0.05)
        start = time.perf_counter()
        job, _ = store.enqueue(owner=OWNER, payload=payload, estimated_seconds=estimate)
        while (done := store.get(OWNER, job.id)) is not None and not done.status.terminal:
            if time.perf_counter() - start > timeout:
                raise SystemExit(f"the sweep took over {timeout:.0f} s")
            time.sleep(0.02)
        wall = time.perf_counter() - start
    finally:
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            proc.wait(timeout=60)
    assert done is not None
    if done.status is not JobStatus.SUCCEEDED:
        raise SystemExit(f"the sweep ended {done.status.value}: {done.error}")
    store.db.dispose()
    return wall, done.result or {}, done.tasks is not None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--database", default=None, help="a database URL (default: SQLite in a temp dir); its jobs are left there"
    )
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument(
        "--attack", default="uniform", help="the attack swept (uniform: cheap per step; pgd: ~10x dearer)"
    )
    parser.add_argument("--epsilons", type=int, default=15, help="the attack at this many epsilons, plus nominal")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each way, interleaved; the median is reported")
    parser.add_argument("--timeout", type=float, default=600.0)
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from harvest_core.evaluation.cost import estimate_request
    from harvest_core.evaluation.request import check_request
    from harvest_core.policies.bundle import read_bundle
    from harvest_core.sim.scenario import PRESETS, scenario_sha256
    from harvest_store.blobs import DatabaseBlobs
    from harvest_store.db import Database
    from service.migrate import upgrade
    from workers.config import WorkerSettings
    from workers.jobs import JobPayload

    with tempfile.TemporaryDirectory() as tmp:
        url = args.database or f"sqlite:///{Path(tmp) / 'sweep.db'}"
        upgrade(url)
        data = POLICY.read_bytes()
        sha = hashlib.sha256(data).hexdigest()
        db = Database(url)
        DatabaseBlobs(db).put(sha, data)
        db.dispose()
        scenario = PRESETS["paper-4-targets"]
        payload = JobPayload(
            scenario=scenario.model_dump(mode="json"),
            scenario_ref="preset:paper-4-targets",
            scenario_sha256=scenario_sha256(scenario),
            policy_id="po_" + "0" * 24,
            policy_sha256=sha,
            attacks=[args.attack],
            epsilons=[round(0.01 * (i + 1), 2) for i in range(args.epsilons)],
            episodes=args.episodes,
            seed=7,
        )
        bundle = read_bundle(data)
        checked = check_request(payload.attacks, payload.epsilons, None, None, bundle, None)
        estimate = estimate_request(scenario, checked, bundle, payload.episodes)[0].seconds  # as the service does
        min_task_seconds = WorkerSettings().fanout_min_task_seconds
        auto_splits = estimate >= args.epsilons * min_task_seconds  # the rule, 2 workers live
        ways = (
            ("whole", 1, 0, False),
            ("fanout-1", 1, 2, True),
            ("fanout-2", 2, 2, True),
            ("auto-2", 2, 0, auto_splits),
        )
        times: dict[str, list[float]] = {name: [] for name, *_ in ways}
        reports: dict[str, set[str]] = {name: set() for name, *_ in ways}
        split: dict[str, set[bool]] = {name: set() for name, *_ in ways}
        for _ in range(args.repeat):  # interleaved, so that a busy spell of the machine hits every way alike
            for name, workers, fanout, _expected in ways:
                seconds, report, was_split = _run(url, payload, estimate, workers, fanout, args.timeout)
                times[name].append(seconds)
                reports[name].add(json.dumps(report))
                split[name].add(was_split)
    identical = len(set().union(*reports.values())) == 1
    split_as_expected = all(split[name] == {expected} for name, _, _, expected in ways)
    wall = {name: round(statistics.median(seconds), 2) for name, seconds in times.items()}
    print(
        json.dumps(
            {
                "conditions": 1 + args.epsilons,
                "attack": args.attack,
                "episodes": args.episodes,
                "database": "sqlite" if args.database is None else "given",
                "cpu_count": os.cpu_count(),
                "estimated_seconds": round(estimate, 2),
                "fanout_min_task_seconds": min_task_seconds,
                "split": {name: sorted(found) for name, found in split.items()},
                "wall_s": wall,
                "ratio_whole_1_worker_over_fanout_2_workers": round(wall["whole"] / wall["fanout-2"], 2),
                "ratio_fanout_1_worker_over_fanout_2_workers": round(wall["fanout-1"] / wall["fanout-2"], 2),
                "ratio_fanout_1_worker_over_whole_1_worker": round(wall["fanout-1"] / wall["whole"], 2),
                "ratio_whole_1_worker_over_auto_2_workers": round(wall["whole"] / wall["auto-2"], 2),
                "reports_byte_identical": identical,
                "split_as_the_rule_says": split_as_expected,
                "all_wall_s": {name: [round(t, 2) for t in seconds] for name, seconds in times.items()},
                "report_sha256": hashlib.sha256(min(reports["whole"]).encode()).hexdigest(),
            },
            indent=2,
        )
    )
    if not identical or not split_as_expected:
        sys.exit(1)


if __name__ == "__main__":
    main()
