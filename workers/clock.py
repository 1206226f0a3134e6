"""The clock a worker measures its time limits by: the lease's renewal period, the grace period
on shutdown, a job's time limit, and how long a job asked to stop may take to notice.

A worker is handed one (`Worker(clock=...)`); the real one is `SystemClock`. Tests hand it a
`ManualClock` and move time forward themselves, so that no test waits out a real period of the
same order as the one it checks. Leases themselves expire by the database's clock (SQL
`epoch_now`), which no worker clock moves.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """What the worker asks of time."""

    def monotonic(self) -> float:
        """Seconds from an arbitrary origin, never going back."""
        ...

    def wait(self, event: threading.Event, seconds: float) -> bool:
        """Wait until `event` is set or `seconds` of this clock have passed.

        Args:
            event: what ends the wait early.
            seconds: the longest wait, by this clock.

        Returns:
            Whether the event is set.
        """
        ...


class SystemClock:
    """The process's monotonic clock; waits are real waits."""

    def monotonic(self) -> float:
        return time.monotonic()

    def wait(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(seconds)


class ManualClock:
    """A clock that moves only when told to (`advance`); a wait on it ends when its event is set
    or when the clock has been advanced past the wait's end.

    Example:
        >>> import threading
        >>> clock = ManualClock()
        >>> done = threading.Event()
        >>> waiter = threading.Thread(target=clock.wait, args=(done, 5.0))
        >>> waiter.start()
        >>> clock.advance(5.0)
        >>> waiter.join(10)
        >>> waiter.is_alive(), clock.monotonic()
        (False, 5.0)
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = start
        self._moved = threading.Condition()

    def monotonic(self) -> float:
        with self._moved:
            return self._now

    def advance(self, seconds: float) -> None:
        """Move the clock forward by `seconds`, waking the waits that end by then.

        Args:
            seconds: how far, not negative.

        Raises:
            ValueError: for a negative step (a monotonic clock never goes back).
        """
        if seconds < 0:
            raise ValueError(f"a clock moves forward, not by {seconds}")
        with self._moved:
            self._now += seconds
            self._moved.notify_all()

    def wait(self, event: threading.Event, seconds: float) -> bool:
        with self._moved:
            end = self._now + seconds
            # Wakes on each advance; a short real timeout also catches `event` being set, which
            # does not notify this condition.
            while not event.is_set() and self._now < end:
                self._moved.wait(0.01)
        return event.is_set()
