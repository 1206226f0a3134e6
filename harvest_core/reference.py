"""One episode, one scalar at a time, in plain Python floats: the reference the batched
environment is tested against. It shares no code with `channel.py`/`env.py` on purpose
(integral by the closed form in scalar math, completion instants by bisection), so a
broadcasting or masking mistake in the batched path cannot hide in both."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from harvest_core.scenario import Scenario

Point = tuple[float, float]


def rate(p: Point, s: Point, bandwidth: float, k: float, h: float) -> float:
    d2 = (p[0] - s[0]) ** 2 + (p[1] - s[1]) ** 2 + h * h
    return bandwidth * math.log2(1.0 + k / d2)


def move_integral(p0: Point, p1: Point, s: Point, bandwidth: float, k: float, h: float, t: float = 1.0) -> float:
    """integral_0^t rate(p0 + u (p1 - p0)) du, by the closed form (Gauss-Legendre when short)."""
    vx, vy = (p1[0] - p0[0]) * t, (p1[1] - p0[1]) * t
    length = math.hypot(vx, vy)
    dx, dy = p0[0] - s[0], p0[1] - s[1]
    if length == 0.0:
        return t * rate(p0, s, bandwidth, k, h)
    ux, uy = vx / length, vy / length
    x0 = dx * ux + dy * uy
    r1_sq = (dx * uy - dy * ux) ** 2 + h * h
    r1, r2 = math.sqrt(r1_sq), math.sqrt(r1_sq + k)
    x1 = x0 + length
    if length > r1:
        g = (x1 * math.log1p(k / (x1 * x1 + r1_sq)) - x0 * math.log1p(k / (x0 * x0 + r1_sq))
             + 2 * r2 * math.atan2(length * r2, r2 * r2 + x0 * x1) - 2 * r1 * math.atan2(length * r1, r1_sq + x0 * x1))
        mean = g / length
    else:
        import numpy as np

        nodes, weights = np.polynomial.legendre.leggauss(16)
        mean = sum(w / 2 * math.log1p(k / ((x0 + length * (n + 1) / 2) ** 2 + r1_sq)) for n, w in zip(nodes, weights, strict=True))
    return t * bandwidth / math.log(2.0) * mean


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
                return sum(move_integral(p, q, tg.position, tg.bandwidth, tg.k, sc.height, t) for p, q in zip(self.positions, ends, strict=True))

            total = harvested(1.0)
            self.collected[i] = tg.data if total >= left else self.collected[i] + total
            if self._complete(i):
                t_star = _bisect(lambda t, left=left, harvested=harvested: harvested(t) - left) if total >= left else 1.0
                self.completion[i] = self.steps + t_star
        self.positions = ends
        self.steps += 1
        far = max(math.dist(p, a.final) for p, a in zip(self.positions, sc.agents, strict=True))
        self.done = all(c is not None for c in self.completion) and far <= sc.arrive_tol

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
        return {"steps": self.steps, "completed": self.done, "ect": self.steps + hover + travel, "hover_time": hover,
                "travel_time": travel, "target_time": times, "target_estimated": [c is None for c in self.completion]}
