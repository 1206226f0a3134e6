"""How benchmarks/docs_check.py compares the figures a document quotes with what a command
printed: a quoted line matches a printed line of the same words (whitespace free, `…` any run of
non-blank characters, ignored parts left out), and each of its numbers is exact to the decimals
quoted or within a relative tolerance."""

from __future__ import annotations

import re
from decimal import Decimal

NUMBER_TEXT = r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"
NUMBER = re.compile(NUMBER_TEXT)
ELLIPSIS = "…"


def line_pattern(quoted: str, ignore: list[str]) -> re.Pattern[str]:
    """A regex that matches a printed line with the quoted line's words, capturing its numbers."""
    spans = sorted((m.start(), m.end()) for rx in ignore for m in re.finditer(rx, quoted))
    parts, pos = [], 0
    for start, end in spans:
        if start >= pos:
            parts.append(_words(quoted[pos:start]))
            parts.append(".*?")
            pos = end
    parts.append(_words(quoted[pos:]))
    return re.compile(r"\s*" + "".join(parts) + r"\s*")


def _words(text: str) -> str:
    out = []
    for piece in re.split(f"({NUMBER_TEXT}|{ELLIPSIS}|\\s+)", text):
        if not piece:
            continue
        if NUMBER.fullmatch(piece):
            out.append(f"({NUMBER_TEXT})")
        elif piece == ELLIPSIS:
            out.append(r"\S*?")
        elif piece.isspace():
            out.append(r"\s+")
        else:
            out.append(re.escape(piece))
    return "".join(out)


def quoted_numbers(quoted: str, ignore: list[str]) -> list[str]:
    """The numbers of a quoted line, as written, outside the ignored parts."""
    for rx in ignore:
        quoted = re.sub(rx, " ", quoted)
    return [m.group(0) for m in NUMBER.finditer(quoted.replace(ELLIPSIS, " "))]


def within(quoted: str, printed: str, tolerance: float) -> bool:
    """Whether a printed number matches a quoted one: equal to the quoted decimals, or within
    `tolerance` relative of it."""
    q, p = Decimal(quoted), Decimal(printed)
    half_quantum = Decimal(5) * Decimal(10) ** (q.as_tuple().exponent - 1)  # type: ignore[operator]
    return abs(p - q) <= half_quantum + Decimal(str(tolerance)) * abs(q)


def stale_figures(quoted: str, actual: str, tolerance: float = 0.0, ignore: list[str] | None = None) -> list[str]:
    """The problems of a quoted output against what was printed: a quoted line (commentary
    left out) printed by no line, or printed with a number off by more than the tolerance."""
    ignore = ignore or []
    printed = [line.rsplit("\r", 1)[-1] for line in actual.split("\n")]  # a progress bar's last redraw
    problems = []
    for line in quoted.splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line:
            continue
        pattern, want = line_pattern(line, ignore), quoted_numbers(line, ignore)
        matches = [m for m in map(pattern.fullmatch, printed) if m is not None]
        if not matches:
            problems.append(f"not printed any more: {line[:160]!r}")
        elif not any(all(within(w, g, tolerance) for w, g in zip(want, m.groups(), strict=True)) for m in matches):
            got = matches[0].groups()
            off = next((w, g) for w, g in zip(want, got, strict=True) if not within(w, g, tolerance))
            band = f"tolerance {tolerance:.0%}" if tolerance else "exact to the decimals quoted"
            problems.append(f"quoted {off[0]}, now {off[1]} ({band}) in {line[:100]!r}")
    return problems
