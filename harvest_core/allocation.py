"""Freed tensor buffers kept for reuse while an evaluation runs (glibc's malloc; elsewhere nothing).

Why: a CPU tensor's memory comes from malloc, and glibc serves a block over its mmap threshold
with a fresh mapping and gives the top of its heap back to the kernel once more than its trim
threshold is free there. Both thresholds start at 128 KiB and the first grows with the blocks
freed, but an evaluation's steps allocate and free many buffers of many sizes (a (5000, 64)
float32 activation is 1.25 MiB; the live rows shrink step by step), so glibc keeps unmapping
memory it is asked for again a moment later, and every page of it is faulted back in, zeroed by
the kernel. Measured on the shipped 64x64 policy (docs/benchmarks.md): about 600 page faults per
forward pass of 5000 rows, and the pass 1.8x slower than with its buffers reused.

`buffers_kept()` raises both thresholds for the length of an evaluation, so freed blocks stay in
the heap where the next step finds them. On leaving, both are set back to the values glibc starts
a process with (128 KiB each) and the heap is trimmed (`malloc_trim`), so a worker between jobs
holds no more than before. mallopt has no getter: a threshold glibc's dynamic rule had moved
before is not known, so "back" means glibc's starting values, and, as after any mallopt of
these parameters, the dynamic rule stays off in that process.
Nothing is computed differently: which addresses the buffers get does not change a number.

Opt-in: the allocator is the whole process's, so only harvest's own entry points enter it (the
`harvest evaluate` command, a worker running a job); `evaluate` called as a library (a
notebook, an SB3 script) leaves the caller's allocator as it was.

Process-wide, like malloc itself: evaluations in several threads share one setting, counted, and
the last to leave restores it.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

# mallopt's parameters (glibc's malloc.h) and the values set while buffers are kept.
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
KEPT_MMAP_THRESHOLD = 32 * 2**20  # glibc's largest on 64 bits: blocks above stay mappings of their own
KEPT_TRIM_THRESHOLD = 2**31 - 1  # mallopt's largest (an int): the heap's top is then never trimmed
GLIBC_START_THRESHOLD = 128 * 2**10  # both thresholds when a process starts (DEFAULT_MMAP_THRESHOLD_MIN)


def _glibc() -> Any | None:
    """The C library when it is glibc (it has mallopt and malloc_trim), else None."""
    try:
        # The symbols already loaded into this process, the C library's among them (not
        # ctypes.util.find_library, which runs a subprocess: 25 ms of every command's start).
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - glibc's own symbol: musl and macOS lack it
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
    except (OSError, AttributeError, TypeError):  # TypeError: Windows has no CDLL(None)
        return None
    return libc


class _Keeper:
    """The count of evaluations inside `buffers_kept`, and the C library it sets."""

    def __init__(self, libc: Any | None) -> None:
        self.libc = libc
        self.inside = 0
        self.took = False  # whether the first of the evaluations inside got the settings
        self.lock = threading.Lock()

    def enter(self) -> bool:
        with self.lock:
            self.inside += 1
            if self.libc is not None and self.inside == 1:
                mmap_set = self.libc.mallopt(M_MMAP_THRESHOLD, KEPT_MMAP_THRESHOLD)
                trim_set = self.libc.mallopt(M_TRIM_THRESHOLD, KEPT_TRIM_THRESHOLD)
                self.took = bool(mmap_set and trim_set)
            return self.took

    def leave(self) -> None:
        with self.lock:
            self.inside -= 1
            if self.libc is None or self.inside > 0:
                return
            # Both back to glibc's starting values, and the heap trimmed now, so the memory the
            # evaluation used goes back at once.
            self.libc.mallopt(M_MMAP_THRESHOLD, GLIBC_START_THRESHOLD)
            self.libc.mallopt(M_TRIM_THRESHOLD, GLIBC_START_THRESHOLD)
            self.libc.malloc_trim(0)


_KEEPER = _Keeper(_glibc())


@contextmanager
def buffers_kept(keeper: _Keeper = _KEEPER) -> Iterator[bool]:
    """Inside, freed buffers stay in the heap for reuse; yields whether the C library took it
    (False where it is not glibc: there the block runs as it would without it)."""
    took = keeper.enter()
    try:
        yield took
    finally:
        keeper.leave()
