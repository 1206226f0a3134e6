"""The supervisor restarts dead workers and stops the rest in order."""

from __future__ import annotations

import os
import signal
import sys
import time

from workers.supervisor import Supervisor

SLEEPER = [sys.executable, "-c", "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0)); time.sleep(120)"]


def _wait(predicate, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_dead_workers_are_replaced_and_stop_ends_them_all() -> None:
    sup = Supervisor(2, command=SLEEPER, grace_seconds=5, check_interval=0.05)
    sup.start()
    try:
        _wait(lambda: len(sup.pids) == 2)
        victim = sup.pids[0]
        os.kill(victim, signal.SIGKILL)
        _wait(lambda: len(sup.pids) == 2 and victim not in sup.pids)
        assert sup.slots[0].restarts + sup.slots[1].restarts == 1
    finally:
        procs = [s.proc for s in sup.slots]
        sup.stop()
    # Ended by SIGTERM (handled, or before the handler was installed), never by SIGKILL.
    assert all(p is not None and p.poll() in (0, -signal.SIGTERM) for p in procs)
    assert sup.pids == []


def test_a_crash_looping_worker_is_restarted_with_backoff() -> None:
    sup = Supervisor(1, command=[sys.executable, "-c", "raise SystemExit(3)"], check_interval=0.05)
    sup.start()
    try:
        time.sleep(4)
    finally:
        sup.stop()
    # Backoff 1 s, 2 s, ... : a handful of restarts in 4 s, not hundreds.
    assert 1 <= sup.slots[0].restarts <= 3
