"""Row ids: time-sortable, so that lists page by id and the queue's claims are first-in,
first-out."""

from __future__ import annotations

import secrets
import threading
import time

_last_micros = 0
_id_lock = threading.Lock()
_CLOCK_DIGITS, _RANDOM_BYTES = 14, 5
# What sortable_id makes (prefixes are 2 to 4 lowercase letters and "_"): anything else is no
# id of ours, so the service answers 404 without a query.
ID_PATTERN = rf"^[a-z]{{2,4}}_[0-9a-f]{{{_CLOCK_DIGITS + 2 * _RANDOM_BYTES}}}$"


def sortable_id(prefix: str) -> str:
    """prefix + 14 hex digits of microseconds + 10 random hex digits.

    Ids sort by creation, so lists page by id and claims (oldest id first) are first-in,
    first-out. Within a process they strictly increase: the clock part is at least one more
    than the last id's, so two ids made in the same tick (or after the clock stepped back)
    still sort in the order they were made; a random tail keeps processes from colliding.
    Ids of the earlier format (12 hex digits of milliseconds) sort before every one of these."""
    global _last_micros
    with _id_lock:
        _last_micros = max(time.time_ns() // 1_000, _last_micros + 1)
        micros = _last_micros
    return f"{prefix}{micros:0{_CLOCK_DIGITS}x}{secrets.token_hex(_RANDOM_BYTES)}"


def new_job_id() -> str:
    return sortable_id("ev_")
