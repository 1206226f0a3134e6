"""Server-side SVG charts for the dashboard: no JavaScript, no CDN, nothing to build, and a
page that is complete (and printable) the moment it arrives. Every text that comes from data
is escaped; the returned Markup is safe to put in a template as is."""

from __future__ import annotations

import math
import secrets
from collections.abc import Sequence
from dataclasses import dataclass, field
from html import escape

from markupsafe import Markup

# Tableau's 10 and four more, in an order that keeps neighbours apart: up to 14 series (one per
# attack on a page, nominal aside) stay distinguishable by hue alone.
PALETTE = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#9467bd",
    "#ff7f0e",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#393b79",
    "#e7ba52",
    "#637939",
    "#843c39",
    "#7b4173",
)
NOMINAL_COLOR = "#555555"
MIN_RATE = 0.01  # the "range": where a target's rate is at least this (SPEC §2 units)


@dataclass
class Series:
    label: str
    color: str
    points: list[tuple[float, float]]
    band: list[tuple[float, float, float]] = field(default_factory=list)  # (x, low, high)
    dashed: bool = False


def color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    """Round tick values covering [low, high] (1, 2, 5 times a power of ten apart)."""
    if not (math.isfinite(low) and math.isfinite(high)) or high <= low:
        return [low]
    raw = (high - low) / max(1, count)
    power = 10 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    start = math.floor(low / step) * step
    ticks, value = [], start
    while value <= high + step * 1e-9:
        ticks.append(round(value, 12))
        value += step
    return ticks


def _fmt(value: float) -> str:
    return f"{value:.4g}"


def _tick_labels(ticks: Sequence[float]) -> list[str]:
    """As many decimals as the step needs: ticks 31.50, 31.52 must not all read 31.5."""
    if len(ticks) < 2:
        return [_fmt(t) for t in ticks]
    step = abs(ticks[1] - ticks[0])
    decimals = max(0, -math.floor(math.log10(step))) if step > 0 else 0
    return [f"{t:.{decimals}f}" for t in ticks]


class _Frame:
    """Maps data coordinates onto a plot area with margins for the axes."""

    def __init__(
        self,
        width: int,
        height: int,
        x: tuple[float, float],
        y: tuple[float, float],
        margin: tuple[int, int, int, int] = (16, 16, 44, 56),
    ) -> None:
        self.width, self.height = width, height
        self.top, self.right, self.bottom, self.left = margin
        self.x0, self.x1 = x if x[1] > x[0] else (x[0] - 0.5, x[0] + 0.5)
        self.y0, self.y1 = y if y[1] > y[0] else (y[0] - 0.5, y[0] + 0.5)

    def px(self, x: float) -> float:
        return self.left + (x - self.x0) / (self.x1 - self.x0) * (self.width - self.left - self.right)

    def py(self, y: float) -> float:
        return self.height - self.bottom - (y - self.y0) / (self.y1 - self.y0) * (self.height - self.top - self.bottom)

    def axes(
        self,
        x_label: str,
        y_label: str,
        x_ticks: Sequence[float],
        y_ticks: Sequence[float],
        x_names: Sequence[str] | None = None,
    ) -> list[str]:
        """The frame, its ticks (x labelled `x_names` where given, else by value) and labels."""
        out = [
            f'<rect x="{self.left}" y="{self.top}" width="{self.width - self.left - self.right}" '
            f'height="{self.height - self.top - self.bottom}" fill="#fff" stroke="#999"/>'
        ]
        x_texts = [escape(n) for n in x_names] if x_names is not None else _tick_labels(x_ticks)
        for t, text in zip(x_ticks, x_texts, strict=True):
            if self.x0 - 1e-12 <= t <= self.x1 + 1e-12:
                x = self.px(t)
                out.append(
                    f'<line x1="{x:.1f}" y1="{self.height - self.bottom}" x2="{x:.1f}" '
                    f'y2="{self.height - self.bottom + 4}" stroke="#666"/>'
                )
                out.append(f'<text x="{x:.1f}" y="{self.height - self.bottom + 16}" text-anchor="middle">{text}</text>')
        for t, text in zip(y_ticks, _tick_labels(y_ticks), strict=True):
            if self.y0 - 1e-12 <= t <= self.y1 + 1e-12:
                y = self.py(t)
                out.append(
                    f'<line x1="{self.left}" y1="{y:.1f}" x2="{self.width - self.right}" y2="{y:.1f}" stroke="#eee"/>'
                )
                out.append(f'<text x="{self.left - 6}" y="{y + 4:.1f}" text-anchor="end">{text}</text>')
        out.append(
            f'<text x="{(self.left + self.width - self.right) / 2:.1f}" y="{self.height - 8}" '
            f'text-anchor="middle">{escape(x_label)}</text>'
        )
        out.append(
            f'<text transform="translate(14 {(self.top + self.height - self.bottom) / 2:.1f}) rotate(-90)" '
            f'text-anchor="middle">{escape(y_label)}</text>'
        )
        return out


def _svg(width: int, height: int, title: str, body: list[str], legend: list[tuple[str, str, bool]]) -> Markup:
    dash = ' stroke-dasharray="5 3"'
    items = "".join(
        '<span class="key"><svg width="22" height="10" aria-hidden="true"><line x1="0" y1="5" x2="22" y2="5" '
        f'stroke="{c}" '
        f'stroke-width="3"{dash if dashed else ""}/></svg>{escape(label)}</span>'
        for label, c, dashed in legend
    )
    svg = (
        f'<svg class="chart" role="img" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'xmlns="http://www.w3.org/2000/svg"><title>{escape(title)}</title>{"".join(body)}</svg>'
    )
    return Markup(f'<figure class="figure">{svg}<figcaption>{items}</figcaption></figure>')


def line_chart(
    series: Sequence[Series],
    *,
    title: str,
    x_label: str,
    y_label: str,
    y_range: tuple[float, float] | None = None,
    width: int = 520,
    height: int = 300,
    x_names: Sequence[str] | None = None,
) -> Markup:
    """Lines with markers, each with an optional shaded band (a confidence interval). With
    `x_names`, x is categorical: point x = i is `x_names[i]` (a policy's versions, in order)."""
    xs = [x for s in series for x, _ in s.points] or [0.0]
    ys = [y for s in series for _, y in s.points] + [v for s in series for _, lo, hi in s.band for v in (lo, hi)]
    ys = [y for y in ys if math.isfinite(y)] or [0.0]
    low, high = y_range or (min(ys), max(ys))
    if y_range is None:
        pad = (high - low) * 0.08 or abs(high) * 0.1 or 1.0
        low, high = low - pad, high + pad
    y_ticks = nice_ticks(low, high)
    if x_names is not None:
        x_ticks: list[float] = [float(i) for i in range(len(x_names))]
        x_span = (-0.3, len(x_names) - 0.7)  # a margin either side of the first and last category
    else:
        x_ticks, x_span = nice_ticks(min(xs), max(xs)), (min(xs), max(xs))
    frame = _Frame(width, height, x_span, (low, high))
    body = frame.axes(x_label, y_label, x_ticks, y_ticks, x_names)

    def where(x: float) -> str:
        return x_names[int(x)] if x_names is not None else f"ε={_fmt(x)}"

    for s in series:
        if s.band:
            upper = " ".join(f"{frame.px(x):.1f},{frame.py(hi):.1f}" for x, _, hi in s.band)
            lower = " ".join(f"{frame.px(x):.1f},{frame.py(lo):.1f}" for x, lo, _ in reversed(s.band))
            body.append(
                f'<polygon class="band" points="{upper} {lower}" fill="{s.color}" fill-opacity="0.18" stroke="none"/>'
            )
        pts = " ".join(f"{frame.px(x):.1f},{frame.py(y):.1f}" for x, y in s.points)
        dash = ' stroke-dasharray="6 4"' if s.dashed else ""
        body.append(f'<polyline class="line" points="{pts}" fill="none" stroke="{s.color}" stroke-width="2"{dash}/>')
        for x, y in s.points:
            body.append(
                f'<circle cx="{frame.px(x):.1f}" cy="{frame.py(y):.1f}" r="3" fill="{s.color}">'
                f"<title>{escape(s.label)}: {escape(where(x))}, {_fmt(y)}</title></circle>"
            )
    return _svg(width, height, title, body, [(s.label, s.color, s.dashed) for s in series])


def bar_chart(
    categories: Sequence[str],
    groups: Sequence[tuple[str, str, Sequence[float]]],
    *,
    title: str,
    y_label: str,
    width: int = 520,
    height: int = 300,
    x_label: str = "target",
) -> Markup:
    """Grouped bars: one group per category, one bar per (label, color, values)."""
    values = [v for _, _, vs in groups for v in vs if math.isfinite(v)] or [0.0]
    frame = _Frame(width, height, (0.0, float(max(1, len(categories)))), (0.0, max(values) * 1.1 or 1.0))
    body = frame.axes(x_label, y_label, [], nice_ticks(0.0, max(values) * 1.1 or 1.0))
    slot = (frame.px(1.0) - frame.px(0.0)) * 0.8 / max(1, len(groups))
    for i, name in enumerate(categories):
        base = frame.px(float(i)) + (frame.px(1.0) - frame.px(0.0)) * 0.1
        body.append(
            f'<text x="{frame.px(i + 0.5):.1f}" y="{height - frame.bottom + 16}" '
            f'text-anchor="middle">{escape(name)}</text>'
        )
        for g, (label, c, vs) in enumerate(groups):
            v = vs[i] if i < len(vs) and math.isfinite(vs[i]) else 0.0
            top = frame.py(v)
            body.append(
                f'<rect class="bar" x="{base + g * slot:.1f}" y="{top:.1f}" width="{max(1.0, slot - 2):.1f}" '
                f'height="{frame.py(0.0) - top:.1f}" fill="{c}"><title>{escape(label)} {escape(name)}: '
                f"{_fmt(v)}</title></rect>"
            )
    return _svg(width, height, title, body, [(label, c, False) for label, c, _ in groups])


def coverage_radius(bandwidth: float, k: float, height: float, min_rate: float = MIN_RATE) -> float:
    """Horizontal distance within which a target's rate is >= min_rate (SPEC §2 solved for
    the distance: B log2(1 + K / (d^2 + h^2)) >= r); 0 when even overhead is below it."""
    d_sq = k / (2.0 ** (min_rate / bandwidth) - 1.0) - height * height
    return math.sqrt(d_sq) if d_sq > 0 else 0.0


def trajectory_map(
    scenario: dict, paths: Sequence[tuple[str, bool, list[list[list[float]]]]], *, title: str, size: int = 420
) -> Markup:
    """The scenario's map: targets with their range (rate >= MIN_RATE), agents' start and
    final points, and each (label, dashed, positions[step][agent]) path, one colour per agent."""
    targets, agents = scenario["targets"], scenario["agents"]
    radii = [coverage_radius(t["bandwidth"], t["k"], scenario["height"]) for t in targets]
    if scenario.get("bounds"):
        (x0, x1), (y0, y1) = scenario["bounds"]
    else:
        pts = [t["position"] for t in targets] + [p for a in agents for p in (a["start"], a["final"])]
        pts += [p for _, _, steps in paths for row in steps for p in row]
        x0, x1 = min(p[0] for p in pts) - 1, max(p[0] for p in pts) + 1
        y0, y1 = min(p[1] for p in pts) - 1, max(p[1] for p in pts) + 1
    span = max(x1 - x0, y1 - y0) or 1.0
    frame = _Frame(size, size, (x0, x0 + span), (y0, y0 + span), margin=(16, 16, 40, 48))
    scale = frame.px(x0 + 1.0) - frame.px(x0)
    body = frame.axes("x", "y", nice_ticks(x0, x0 + span), nice_ticks(y0, y0 + span))
    clip = f"plot-{secrets.token_hex(4)}"  # unique: a compare page has two maps
    body.append(
        f'<clipPath id="{clip}"><rect x="{frame.left}" y="{frame.top}" '
        f'width="{size - frame.left - frame.right}" height="{size - frame.top - frame.bottom}"/></clipPath><g '
        f'clip-path="url(#{clip})">'
    )
    for i, (t, r) in enumerate(zip(targets, radii, strict=True)):
        cx, cy = frame.px(t["position"][0]), frame.py(t["position"][1])
        body.append(
            f'<circle class="range" cx="{cx:.1f}" cy="{cy:.1f}" r="{r * scale:.1f}" fill="#f5c518" '
            'fill-opacity="0.08" stroke="#c9a100" stroke-dasharray="3 3">'
            f"<title>target {i + 1}: rate ≥ {MIN_RATE} within {r:.3g}</title></circle>"
        )
    for label, dashed, steps in paths:
        for j in range(len(agents)):
            pts = " ".join(f"{frame.px(row[j][0]):.1f},{frame.py(row[j][1]):.1f}" for row in steps if j < len(row))
            dash = ' stroke-dasharray="6 4"' if dashed else ""
            body.append(
                f'<polyline class="path" points="{pts}" fill="none" stroke="{color(j)}" stroke-width="2"{dash}>'
                f"<title>{escape(label)}, agent {j + 1}</title></polyline>"
            )
    body.append("</g>")
    for i, t in enumerate(targets):
        cx, cy = frame.px(t["position"][0]), frame.py(t["position"][1])
        body.append(
            f'<rect x="{cx - 5:.1f}" y="{cy - 5:.1f}" width="10" height="10" fill="#333"><title>target '
            f"{i + 1}: data {_fmt(t['data'])}</title></rect>"
            f'<text x="{cx + 8:.1f}" y="{cy - 6:.1f}">T{i + 1}</text>'
        )
    for j, a in enumerate(agents):
        for key, shape in (("start", "circle"), ("final", "star")):
            px, py = frame.px(a[key][0]), frame.py(a[key][1])
            mark = (
                f'<circle cx="{px:.1f}" cy="{py:.1f}" r="5" fill="{color(j)}"/>'
                if shape == "circle"
                else f'<path d="M{px:.1f} {py - 6:.1f} L{px + 6:.1f} {py + 5:.1f} L{px - 6:.1f} {py + 5:.1f} Z" '
                f'fill="{color(j)}"/>'
            )
            body.append(f"<g><title>agent {j + 1} {key}</title>{mark}</g>")
    legend = [(label, "#444", dashed) for label, dashed, _ in paths]
    legend += [(f"agent {j + 1}", color(j), False) for j in range(len(agents))]
    return _svg(size, size, title, body, legend)
