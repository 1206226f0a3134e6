"""One attempt at one job, as the job's code (`should_cancel`, `progress`) and the worker's
heartbeat thread both see it: why it should stop, by the worker's clock (workers.clock)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from enum import StrEnum

from sqlalchemy.exc import SQLAlchemyError

from workers.clock import Clock
from workers.jobs import Claim
from workers.store import JobStore

log = logging.getLogger("harvest.worker")

PROGRESS_INTERVAL_S = 0.25  # progress writes are throttled; the last one (1.0) always goes


class Stop(StrEnum):
    """Why a job is being asked to stop, most binding first."""

    LOST = "lost"  # another attempt holds the job now: write nothing more
    CANCEL = "cancel"
    TIMEOUT = "timeout"
    SHUTDOWN = "shutdown"


class Attempt:
    """One attempt at one job, as the job's code and the heartbeat thread both see it."""

    def __init__(
        self,
        claim: Claim,
        store: JobStore,
        stop_deadline: Callable[[], float | None],
        time_limit: float,
        clock: Clock,
    ) -> None:
        self.claim = claim
        self.store = store
        self.clock = clock
        self.lost = False  # another attempt holds the job now: write nothing more
        self.cancel_requested = claim.job.cancel_requested
        self.time_limit = time_limit
        self.started = self.clock.monotonic()
        self.asked_to_stop_at: float | None = None  # when should_cancel first had a reason
        self._stop_deadline = stop_deadline
        self._last_progress = 0.0
        self._outcome_taken = False
        self._outcome_lock = threading.Lock()

    def take_outcome(self) -> bool:
        """True for the first caller only: the job's thread and the heartbeat thread (for a job
        that does not stop when asked) never both write an outcome."""
        with self._outcome_lock:
            taken, self._outcome_taken = self._outcome_taken, True
            return not taken

    @property
    def shutting_down(self) -> bool:
        deadline = self._stop_deadline()
        return deadline is not None and self.clock.monotonic() >= deadline

    @property
    def timed_out(self) -> bool:
        return self.clock.monotonic() - self.started >= self.time_limit

    def stop_reason(self) -> Stop | None:
        if self.lost:
            return Stop.LOST
        if self.cancel_requested:
            return Stop.CANCEL
        if self.timed_out:
            return Stop.TIMEOUT
        if self.shutting_down:
            return Stop.SHUTDOWN
        return None

    def should_cancel(self) -> bool:
        if self.stop_reason() is None:
            return False
        if self.asked_to_stop_at is None:
            self.asked_to_stop_at = self.clock.monotonic()
        return True

    def progress(self, fraction: float) -> None:
        now = self.clock.monotonic()
        if fraction < 1.0 and now - self._last_progress < PROGRESS_INTERVAL_S:
            return
        self._last_progress = now
        try:
            if not self.store.set_progress(self.claim.job.id, self.claim.lease_token, fraction):
                self.lost = True
        except SQLAlchemyError as exc:  # progress is advisory: the job goes on without it
            log.warning("progress of %s not recorded: %s", self.claim.job.id, exc)
