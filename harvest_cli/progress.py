"""A progress bar on stderr (stdout carries JSON and must stay clean).

Kept rather than tqdm or rich: on a pipe or a CI log it prints one plain line per 10% (tqdm
would write carriage-return redraws into the log), it needs no dependency in the CLI install,
and the evaluator only reports a fraction (no item counts for a library's rate column)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """Redraws one line on a terminal; on a pipe or CI log prints a line every 10%."""

    def __init__(self, label: str, stream: TextIO | None = None, enabled: bool = True):
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.started = time.monotonic()
        self._last_draw = 0.0
        self._last_decile = -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        fraction = min(max(fraction, 0.0), 1.0)
        elapsed = time.monotonic() - self.started
        if self.tty:
            now = time.monotonic()
            if now - self._last_draw < 0.1 and fraction < 1.0:
                return
            self._last_draw = now
            filled = int(30 * fraction)
            eta = f" eta {elapsed / fraction - elapsed:5.1f}s" if 0 < fraction < 1 else ""
            self.stream.write(
                f"\r\033[K{self.label} [{'#' * filled}{'.' * (30 - filled)}] {100 * fraction:5.1f}% "
                f"{elapsed:6.1f}s{eta}"
            )
            if fraction >= 1.0:
                self.stream.write("\n")
        else:
            decile = int(10 * fraction)
            if decile <= self._last_decile:
                return
            self._last_decile = decile
            eta = f", eta {elapsed / fraction - elapsed:.1f}s" if 0 < fraction < 1 else ""
            self.stream.write(f"{self.label}: {10 * decile}% ({elapsed:.1f}s{eta})\n")
        self.stream.flush()
