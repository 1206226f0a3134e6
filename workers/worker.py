"""The worker loop: claim a job, run it under a renewed lease, write the outcome (fenced).

Threads: the main thread runs jobs; while one runs, a heartbeat thread renews its lease, reads
its cancel flag and keeps this worker's row in worker_heartbeats fresh (the idle loop does the
latter between jobs).

A job is asked to stop through its `should_cancel` callback, which answers True when:
- its cancel was requested (through the API): the job ends `cancelled`;
- it has run for `job_timeout_seconds`: it ends `failed`, "ran over the N s time limit";
- the worker is shutting down: SIGTERM/SIGINT stop claiming, the job in hand gets
  `grace_seconds` to finish, then is asked to stop and is released back to `queued` (the
  attempt does not count), for another worker to run from the start. A second signal skips
  what is left of the grace period.
A job that does not stop within STOP_WAIT_S of being asked (a phase that does not poll
should_cancel) has that outcome written for it by the heartbeat thread, which then stops
renewing the lease: nothing the job writes later can land.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import secrets
import signal
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy.exc import SQLAlchemyError

from harvest_core.errors import EvaluationCancelled, HarvestError
from harvest_store.blobs import open_blobs
from harvest_store.db import Database, redact_url
from workers.attempt import Attempt, Stop
from workers.clock import Clock, SystemClock
from workers.config import WorkerSettings
from workers.episodes import record_episodes
from workers.jobs import Claim, JobStatus, ReportText
from workers.runner import RunJob, run_evaluation
from workers.store import JobStore
from workers.sweep import assemble_report, parts_of

log = logging.getLogger("harvest.worker")

# How long a job asked to stop (cancel, time limit, shutdown) may take to notice before the
# heartbeat thread writes its outcome for it. With one heartbeat (<= 2 s) on top, well inside
# the supervisor's STOP_MARGIN_S, so a shut-down worker's job is released, not lost.
STOP_WAIT_S = 2.0


class InvalidReport(HarvestError):
    """An evaluation's result that is not a SPEC §7 report: the job fails with this reason
    (another attempt would compute the same), and nothing is stored."""


def report_text(result: dict[str, Any]) -> ReportText:
    """An evaluation's report as `Report` serialises it, which JobStore.finish stores as it is and
    the API's GET returns without validating it again (docs/benchmarks.md, API). Only a result
    that validates as the report and whose text reads back to itself (no NaN or infinity, which
    would be serialised as null) is stored; anything else raises InvalidReport naming why."""
    from pydantic import ValidationError

    from harvest_core.errors import first_error
    from harvest_core.evaluation.report import Report, first_non_finite, report_format

    where = first_non_finite(result)
    if where is not None:
        raise InvalidReport(f"the evaluation's result is not a SPEC §7 report: {where} is not a finite number")
    try:
        report = Report.model_validate(result)
        text = report.model_dump_json(by_alias=True)
        same = Report.model_validate_json(text).model_dump_json(by_alias=True) == text
    except ValidationError as exc:
        raise InvalidReport(f"the evaluation's result is not a SPEC §7 report: {first_error(exc, 'report')}") from None
    if not same:
        raise InvalidReport("the evaluation's result is not a SPEC §7 report: it does not read back as itself")
    return ReportText(text, report_format(), None if report.gate is None else report.gate.passed)


class Worker:
    """A worker on one job store: claims jobs and runs them under a renewed lease (the
    module's docstring has the rules).

    Args:
        store: the job queue.
        settings: lease, grace and time-limit periods, and where blobs are kept.
        run_job: what runs a job's payload (harvest_core's evaluate by default).
        worker_id: unique per process (default: host, pid and a random suffix).
        parent_pid: stop when this process (the supervisor) is gone.
        clock: what the periods are measured by (workers.clock; the system's by default).
    """

    def __init__(
        self,
        store: JobStore,
        settings: WorkerSettings,
        *,
        run_job: RunJob = run_evaluation,
        worker_id: str | None = None,
        parent_pid: int | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.store = store
        self.clock = clock or SystemClock()
        self.parent_pid = parent_pid
        self.settings = settings
        self.run_job = run_job
        self.blobs = open_blobs(settings, store.db)
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"
        self._stopping = threading.Event()
        self._deadline: float | None = None
        self._host = socket.gethostname()
        # Renew well inside the lease, and often enough that a cancel is seen within ~2 s.
        self.beat_interval = min(settings.lease_seconds / 3.0, 2.0)

    # -- lifecycle -------------------------------------------------------------------------

    def request_stop(self, *_signal_args: Any) -> None:
        """Stop claiming; the job in hand gets the grace period. Called again (a second
        Ctrl-C), the job is asked to stop now."""
        if not self._stopping.is_set():
            self._deadline = self.clock.monotonic() + self.settings.grace_seconds
            self._stopping.set()
            log.info("worker %s stopping (grace %.0f s)", self.worker_id, self.settings.grace_seconds)
        elif self._deadline is not None and self._deadline > self.clock.monotonic():
            self._deadline = self.clock.monotonic()
            log.info("worker %s stopping now", self.worker_id)

    def run(self, *, max_jobs: int | None = None, install_signals: bool = True) -> int:
        if install_signals:
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)
        log.info("worker %s polling %s", self.worker_id, redact_url(self.store.db.url))
        done, backoff, last_beat = 0, self.settings.poll_seconds, None
        try:
            while not self._stopping.is_set():
                if self._parent_gone():
                    break
                try:
                    if last_beat is None or self.clock.monotonic() - last_beat >= self.beat_interval:
                        self._worker_beat(current_job=None)
                        last_beat = self.clock.monotonic()
                    worked = self.run_once()
                    backoff = self.settings.poll_seconds
                except SQLAlchemyError as exc:
                    # The database is away (restart, network): wait and try again, more slowly.
                    log.warning("database error, retrying in %.1f s: %s", backoff, _first_line(exc))
                    self._stopping.wait(backoff)
                    backoff = min(backoff * 2, 10.0)
                    continue
                if worked:
                    done += 1
                    if max_jobs is not None and done >= max_jobs:
                        break
                else:
                    self._stopping.wait(self.settings.poll_seconds)
        finally:
            self._stopping.set()
            with contextlib.suppress(SQLAlchemyError):  # else the row ages out of /readyz
                self.store.registry.gone(self.worker_id)
        log.info("worker %s stopped after %d job(s)", self.worker_id, done)
        return 0

    def run_once(self) -> bool:
        """Reclaim expired leases, then claim and run at most one job; False when idle."""
        self.store.reclaim_expired()
        claim = self.store.claim(self.worker_id, self.settings.lease_seconds)
        if claim is None:
            return False
        self._execute(claim)
        return True

    # -- one job ---------------------------------------------------------------------------

    def _execute(self, claim: Claim) -> None:
        job = claim.job
        attempt = Attempt(claim, self.store, lambda: self._deadline, self.settings.job_timeout_seconds, self.clock)
        done = threading.Event()
        beat = threading.Thread(target=self._beat_job, args=(attempt, done), name="heartbeat", daemon=True)
        beat.start()
        log.info("job %s claimed (attempt %d/%d)", job.id, job.attempts, job.max_attempts)
        started = time.monotonic()
        try:
            if attempt.should_cancel():  # cancelled (or shutting down) between the claim and now
                raise EvaluationCancelled("stopped before it started")
            result = self._run(attempt)
            # An evaluation's report is stored as the API serialises it, and only if it is one; a
            # sweep's task's part-report is the sweep's own business (workers.sweep assembles them).
            stored = None if result is None else report_text(result) if job.parent_id is None else result
        except EvaluationCancelled as exc:
            reason = attempt.stop_reason()
            if reason is None:  # not asked to stop: the job's own error, like any other below
                self._fail(attempt, str(exc) or "the evaluation stopped by itself")
            else:
                self._write_stop(attempt, reason)
        except HarvestError as exc:
            # The request itself is wrong (bad gate, budget violation...): another attempt
            # would fail the same way, so fail now with the core's one-line message.
            self._fail(attempt, str(exc))
        except Exception as exc:
            log.exception("job %s attempt %d crashed", job.id, job.attempts)
            message = f"attempt {job.attempts} failed: {type(exc).__name__}: {exc}"
            self._write(attempt, lambda: self.store.retry_or_fail(job.id, claim.lease_token, message) is not None)
        else:
            if stored is not None:
                self._write(
                    attempt, lambda: self.store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result=stored)
                )
        finally:
            done.set()
            beat.join()
        log.info("job %s attempt %d done in %.2f s", job.id, job.attempts, time.monotonic() - started)

    def _run(self, attempt: Attempt) -> dict[str, Any] | None:
        """The job's report; None when the job was split into tasks instead (workers.sweep)."""
        job, token = attempt.claim.job, attempt.claim.lease_token
        if job.tasks is not None:  # a split sweep whose tasks have all succeeded
            return assemble_report(job.payload, self.store.sweeps.tasks_of(job.id), self.blobs)
        parts = parts_of(
            job.payload,
            job.estimated_seconds,
            self.settings,
            lambda: self.store.registry.live(self.settings.lease_seconds),
        )
        if parts is None:
            result = self.run_job(
                job.payload, blobs=self.blobs, progress=attempt.progress, should_cancel=attempt.should_cancel
            )
            # Before the job succeeds, as its episodes were stored: a succeeded job's entries are
            # counted toward its owner's storage (a sweep's are its tasks', which ran them).
            record_episodes(self.store.db, self.blobs, job_id=job.id, owner=job.owner, report=result)
            return result
        self._write(attempt, lambda: self.store.sweeps.fan_out(job.id, token, parts))
        log.info("job %s split into %d tasks", job.id, len(parts))
        return None

    def _fail(self, attempt: Attempt, error: str) -> None:
        job, token = attempt.claim.job, attempt.claim.lease_token
        self._write(attempt, lambda: self.store.finish(job.id, token, JobStatus.FAILED, error=error))

    def _write_stop(self, attempt: Attempt, reason: Stop) -> None:
        """The outcome of a job stopped for `reason`."""
        job, token = attempt.claim.job, attempt.claim.lease_token
        if reason is Stop.LOST:
            log.warning("job %s: lease lost, stopped without writing", job.id)
        elif reason is Stop.CANCEL:
            self._write(
                attempt, lambda: self.store.finish(job.id, token, JobStatus.CANCELLED, error="cancelled on request")
            )
        elif reason is Stop.TIMEOUT:
            log.warning("job %s ran over its %g s time limit", job.id, attempt.time_limit)
            self._fail(attempt, f"ran over the {attempt.time_limit:g} s time limit (HARVEST_JOB_TIMEOUT_SECONDS)")
        else:  # shutting down: give it back; its next attempt starts afresh elsewhere
            log.info("job %s released to the queue (worker shutting down)", job.id)
            self._write(attempt, lambda: self.store.release(job.id, token))

    def _write(self, attempt: Attempt, write: Callable[[], bool]) -> None:
        """An outcome write, retried through brief database trouble. If it never lands, the
        lease lapses and another worker runs the job again: at-least-once, never lost."""
        if not attempt.take_outcome():
            log.info("job %s: its outcome was already written for it; this one is dropped", attempt.claim.job.id)
            return
        for delay in (0.2, 0.5, 1.0, 2.0, 4.0, None):
            try:
                if not write():
                    attempt.lost = True
                    log.warning("job %s: lease lost before the outcome was written; discarded", attempt.claim.job.id)
                return
            except SQLAlchemyError as exc:
                if delay is None:
                    log.error(
                        "job %s: outcome not written (%s); its lease will lapse", attempt.claim.job.id, _first_line(exc)
                    )
                    return
                time.sleep(delay)

    # -- heartbeats ------------------------------------------------------------------------

    def _beat_job(self, attempt: Attempt, done: threading.Event) -> None:
        """While a job runs: renew its lease, pick up a cancel request, show the worker alive,
        and write the outcome of a job that does not stop when asked."""
        job, token = attempt.claim.job, attempt.claim.lease_token
        while not self.clock.wait(done, self.beat_interval):
            self._parent_gone()
            try:
                lease = self.store.heartbeat(job.id, token, self.settings.lease_seconds)
                attempt.lost = attempt.lost or not lease.held
                attempt.cancel_requested = attempt.cancel_requested or lease.cancel_requested
                self._worker_beat(current_job=job.id)
            except SQLAlchemyError as exc:  # the next beat may get through before the lease lapses
                log.warning("heartbeat of %s failed: %s", job.id, _first_line(exc))
            if attempt.lost:
                return
            attempt.should_cancel()  # starts the clock below when there is a reason to stop
            asked = attempt.asked_to_stop_at
            if asked is not None and self.clock.monotonic() - asked >= STOP_WAIT_S and not done.is_set():
                reason = attempt.stop_reason()
                if reason is not None:
                    log.warning(
                        "job %s has not stopped %.0f s after being asked (%s); writing its outcome",
                        job.id,
                        STOP_WAIT_S,
                        reason,
                    )
                    self._write_stop(attempt, reason)
                    attempt.lost = True  # whatever the job returns now is not written
                    return

    def _parent_gone(self) -> bool:
        """A supervised worker whose supervisor vanished stops (its job: as on SIGTERM)."""
        if self.parent_pid is None or os.getppid() == self.parent_pid:
            return False
        if not self._stopping.is_set():
            log.warning("parent process %d is gone", self.parent_pid)
            self.request_stop()
        return True

    def _worker_beat(self, current_job: str | None) -> None:
        self.store.registry.beat(self.worker_id, hostname=self._host, pid=os.getpid(), current_job=current_job)


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _load_callable(spec: str) -> RunJob:
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def main(argv: list[str] | None = None) -> int:
    """One worker process (`harvest worker`, or `python -m workers`); settings from HARVEST_*."""
    parser = argparse.ArgumentParser(prog="python -m workers", description=main.__doc__)
    # For tests and experiments: run module:function instead of harvest_core's evaluate.
    parser.add_argument("--run-job", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--max-jobs", type=int, default=None, help="exit after this many jobs")
    parser.add_argument("--parent-pid", type=int, default=None, help="stop when this process is gone")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")
    import torch
    from threadpoolctl import threadpool_limits

    # Workers are processes, several a machine: one intra-op thread each avoids oversubscription,
    # numpy's BLAS included (its second thread spins: a certificate's products cost up to 5x the
    # CPU time, benchmarks/cost_calibration.py), as the cost model's estimates assume.
    torch.set_num_threads(1)
    threadpool_limits(limits=1, user_api="blas")
    settings = WorkerSettings()
    store = JobStore(Database(settings.database_url, busy_timeout_s=settings.sqlite_busy_timeout_seconds, pool_size=2))
    run_job = _load_callable(args.run_job) if args.run_job else run_evaluation
    try:
        return Worker(store, settings, run_job=run_job, worker_id=settings.worker_id, parent_pid=args.parent_pid).run(
            max_jobs=args.max_jobs
        )
    finally:
        store.db.dispose()
