"""N worker processes for `harvest serve`, each restarted when it dies.

Workers are separate interpreters (`python -m workers`), not forks: torch and database
connections do not survive fork() well, and a crashed worker cannot take the API down. They run
in their own process group, so a Ctrl-C in the terminal reaches only the server, which then
stops them in order (SIGTERM, a grace period, SIGKILL); each also watches its parent and stops
if the server vanishes without doing that.

The supervisor names each worker it starts (HARVEST_WORKER_ID), so when one dies it gives that
worker's job back to the queue at once (JobStore.release_dead_worker, fenced by the worker id)
instead of leaving it for the lease to lapse: a crash costs seconds, not a lease. A frozen
worker is still alive to the supervisor; its lease catches it.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from sqlalchemy.exc import SQLAlchemyError

from workers.store import JobStore

log = logging.getLogger("harvest.supervisor")

MIN_UPTIME_S = 5.0  # a worker that dies sooner than this is crash-looping: back off
MAX_BACKOFF_S = 30.0
# On stop, a worker gets its grace period (for its job to finish), then this long to stop the
# job and release it (cooperative jobs stop within a step; a job that does not is released by
# the worker's heartbeat thread within workers.worker.STOP_WAIT_S plus one heartbeat), before
# it is killed.
STOP_MARGIN_S = 10.0


@dataclass
class _Slot:
    index: int
    proc: subprocess.Popen[bytes] | None = None
    worker_id: str = ""
    started: float = 0.0
    backoff: float = 0.0
    restart_at: float = 0.0
    restarts: int = field(default=0)


class Supervisor:
    def __init__(
        self,
        n: int,
        *,
        command: Sequence[str] | None = None,
        env: dict[str, str] | None = None,
        grace_seconds: float = 20.0,
        check_interval: float = 0.5,
        store: JobStore | None = None,
    ) -> None:
        if n < 0:
            raise ValueError("the number of workers must be >= 0")
        self.command = list(command or [sys.executable, "-m", "workers", "--parent-pid", str(os.getpid())])
        self.env = env
        self.store = store  # where a dead worker's job is given back; None: to its lease
        self.grace_seconds = grace_seconds
        self.check_interval = check_interval
        self.slots = [_Slot(i) for i in range(n)]
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="supervisor", daemon=True)
        self._lock = threading.Lock()

    @property
    def pids(self) -> list[int]:
        with self._lock:
            return [s.proc.pid for s in self.slots if s.proc is not None and s.proc.poll() is None]

    def start(self) -> None:
        with self._lock:
            for slot in self.slots:
                self._spawn(slot)
        self._thread.start()

    def _spawn(self, slot: _Slot) -> None:
        # Unique per process started, as the fence of release_dead_worker needs.
        slot.worker_id = f"{socket.gethostname()}:sup{os.getpid()}.{slot.index}:{secrets.token_hex(4)}"
        env = {**(os.environ if self.env is None else self.env), "HARVEST_WORKER_ID": slot.worker_id}
        slot.proc = subprocess.Popen(self.command, env=env, process_group=0)
        slot.started = time.monotonic()
        log.info("worker %d started (pid %d, id %s)", slot.index, slot.proc.pid, slot.worker_id)

    def _release(self, worker_id: str, code: int) -> None:
        """Give a dead worker's job back now. Best effort: if the database is away, the job's
        lease still lapses and any worker reclaims it."""
        if self.store is None:
            return
        try:
            released = self.store.release_dead_worker(worker_id, f"its process exited with {code}")
            self.store.registry.gone(worker_id)
        except SQLAlchemyError as exc:
            log.warning("could not release the job of dead worker %s (its lease will): %s", worker_id, exc)
            return
        if released:
            log.warning("released the job of dead worker %s to the queue", worker_id)

    def _watch(self) -> None:
        while not self._stopping.wait(self.check_interval):
            dead: list[tuple[str, int]] = []
            with self._lock:
                if self._stopping.is_set():
                    return
                now = time.monotonic()
                for slot in self.slots:
                    if slot.proc is None:
                        if now >= slot.restart_at:
                            self._spawn(slot)
                            slot.restarts += 1
                        continue
                    code = slot.proc.poll()
                    if code is None:
                        continue
                    uptime = now - slot.started
                    slot.backoff = 0.0 if uptime >= MIN_UPTIME_S else min(max(1.0, slot.backoff * 2), MAX_BACKOFF_S)
                    slot.restart_at = now + slot.backoff
                    slot.proc = None
                    dead.append((slot.worker_id, code))
                    log.warning(
                        "worker %d exited with %s after %.1f s; restarting in %.0f s",
                        slot.index,
                        code,
                        uptime,
                        slot.backoff,
                    )
            for worker_id, code in dead:  # outside the lock: a database call
                self._release(worker_id, code)

    def stop(self) -> None:
        """SIGTERM every worker (each lets its job finish within grace_seconds, or stops it and
        gives it back to the queue), then SIGKILL those still there STOP_MARGIN_S later. A
        Ctrl-C meanwhile is passed on as a second SIGTERM: the workers skip the rest of their
        grace period."""
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join()
        slots = [s for s in self.slots if s.proc is not None]
        procs = [s.proc for s in slots if s.proc is not None]
        self._terminate(procs)
        try:
            self._reap(procs, time.monotonic() + self.grace_seconds + STOP_MARGIN_S)
        except KeyboardInterrupt:
            log.warning("stopping the workers now")
            self._terminate(procs)
            self._reap(procs, time.monotonic() + STOP_MARGIN_S)
        for slot in slots:  # a worker that had to be killed could not give its job back itself
            if slot.proc is not None and slot.proc.returncode not in (0, None):
                self._release(slot.worker_id, slot.proc.returncode)

    @staticmethod
    def _terminate(procs: list[subprocess.Popen[bytes]]) -> None:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)

    @staticmethod
    def _reap(procs: list[subprocess.Popen[bytes]], deadline: float) -> None:
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("worker pid %d did not stop in time; killing it", proc.pid)
                proc.kill()
                proc.wait()
