"""One episode, one scalar at a time, in plain Python floats: the reference the batched
environment is tested against. It shares no code with `channel.py`/`env.py` on purpose
(integrals by composite quadrature instead of the closed form, completion instants by
bisection instead of Newton), so a mistake in the batched path cannot hide in both."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from harvest_core.sim.scenario import Scenario

Point = tuple[float, float]
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(8)
_NODES, _WEIGHTS = (_GL_NODES + 1.0) / 2.0, _GL_WEIGHTS / 2.0  # on [0, 1], weights sum to 1


def rate(p: Point, s: Point, bandwidth: float, k: float, h: float) -> float:
    d2 = (p[0] - s[0]) ** 2 + (p[1] - s[1]) ** 2 + h * h
    return bandwidth * math.log2(1.0 + k / d2)


def move_integral(p0: Point, p1: Point, s: Point, bandwidth: float, k: float, h: float, t: float = 1.0) -> float:
    """integral_0^t rate(p0 + u (p1 - p0)) du by composite 8-point Gauss-Legendre, with panels
    no longer than a quarter of the closest distance (incl. h) to the target, so that the
    rule stays far from the integrand's complex singularities. Slow, simple, and sharing
    nothing with the closed form of `channel.py`."""
    if t == 0.0:
        return 0.0
    vx, vy = (p1[0] - p0[0]) * t, (p1[1] - p0[1]) * t
    length = math.hypot(vx, vy)
    if length == 0.0:
        return t * rate(p0, s, bandwidth, k, h)
    # Closest approach of the segment to the target, with the height.
    u = min(max(((s[0] - p0[0]) * vx + (s[1] - p0[1]) * vy) / (length * length), 0.0), 1.0)
    nearest = math.sqrt((p0[0] + u * vx - s[0]) ** 2 + (p0[1] + u * vy - s[1]) ** 2 + h * h)
    panels = min(max(8, math.ceil(4 * length / nearest)), 20_000)
    edges = np.linspace(0.0, 1.0, panels + 1)
    width = (edges[1:] - edges[:-1])[:, None]
    us = (edges[:-1, None] + width * _NODES[None, :]).ravel()
    d2 = (p0[0] + us * vx - s[0]) ** 2 + (p0[1] + us * vy - s[1]) ** 2 + h * h
    values = bandwidth * np.log1p(k / d2) / math.log(2.0)
    return t * float((values.reshape(panels, -1) * width * _WEIGHTS[None, :]).sum())


def _bisect(f: Callable[[float], float], lo: float = 0.0, hi: float = 1.0) -> float:
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return hi


@dataclass
class ReferenceEpisode:
    scenario: Scenario
    positions: list[Point] = field(init=False)
    collected: list[float] = field(init=False)
    completion: list[float | None] = field(init=False)
    steps: int = 0
    done: bool = False

    def __post_init__(self) -> None:
        self.positions = [tuple(map(float, a.start)) for a in self.scenario.agents]
        self.collected = [0.0] * self.scenario.n_targets
        self.completion = [0.0 if self._complete(i) else None for i in range(self.scenario.n_targets)]

    def _complete(self, i: int) -> bool:
        d = self.scenario.targets[i].data
        return d - self.collected[i] <= 1e-9 * max(1.0, d)

    def step(self, actions: list[tuple[float, float]]) -> None:
        sc = self.scenario
        if self.done or self.steps >= sc.max_steps:
            return
        ends = []
        for (x, y), (rho, alpha) in zip(self.positions, actions, strict=True):
            rho = min(max(rho, 0.0), sc.rho_max)
            qx, qy = x + rho * math.cos(alpha), y + rho * math.sin(alpha)
            if sc.bounds is not None:
                qx = min(max(qx, sc.bounds[0][0]), sc.bounds[0][1])
                qy = min(max(qy, sc.bounds[1][0]), sc.bounds[1][1])
            ends.append((qx, qy))
        for i, tg in enumerate(sc.targets):
            if self.completion[i] is not None:
                continue
            left = tg.data - self.collected[i]

            def harvested(t: float, tg: object = tg) -> float:
                return sum(
                    move_integral(p, q, tg.position, tg.bandwidth, tg.k, sc.height, t)
                    for p, q in zip(self.positions, ends, strict=True)
                )

            total = harvested(1.0)
            self.collected[i] = tg.data if total >= left else self.collected[i] + total
            if self._complete(i):
                t_star = (
                    _bisect(lambda t, left=left, harvested=harvested: harvested(t) - left) if total >= left else 1.0
                )
                self.completion[i] = self.steps + t_star
        self.positions = ends
        self.steps += 1
        far = max(math.dist(p, a.final) for p, a in zip(self.positions, sc.agents, strict=True))
        home = sc.termination == "data" or far <= sc.arrive_tol
        self.done = all(c is not None for c in self.completion) and home

    def outcome(self) -> dict[str, object]:
        sc = self.scenario
        finish = []
        for i, tg in enumerate(sc.targets):
            if self.completion[i] is not None:
                finish.append(0.0)
            else:
                total_rate = sum(rate(p, tg.position, tg.bandwidth, tg.k, sc.height) for p in self.positions)
                finish.append((tg.data - self.collected[i]) / total_rate)
        hover = max(finish)
        travel = max(math.dist(p, a.final) for p, a in zip(self.positions, sc.agents, strict=True)) / sc.rho_max
        times = [c if c is not None else self.steps + f for c, f in zip(self.completion, finish, strict=True)]
        return {
            "steps": self.steps,
            "completed": self.done,
            "ect": self.steps + hover + travel,
            "hover_time": hover,
            "travel_time": travel,
            "target_time": times,
            "target_estimated": [c is None for c in self.completion],
        }
