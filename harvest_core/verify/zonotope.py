"""Zonotopes in float64 with outward rounding: the set arithmetic of the closed-loop bound.

A zonotope is {c + G e : e in [-1, 1]^S}: centre c (n,) and generators G (n, S), one column
per noise symbol. Every symbol is shared by every zonotope of one bound (the columns of all of
them refer to one list of symbols, and a zonotope with fewer columns has zeros for the later
ones), so an affine map of a zonotope keeps its correlation with every other: the positions
after ten steps remember which perturbations moved them, and a perturbation that pushes an
agent one way at step 3 is the same symbol that pushes it back through the policy at step 4.

Operations (each sound: the result contains the image of every point of the operand):
- affine maps W z + b: exact on c and G; the float64 rounding of the products is a fresh
  symbol per output of radius gamma_n (|W| (|c| + |G| 1) + |b|) (Higham's bound for a dot
  product of length n, doubled);
- an elementwise function f with a linear relaxation lambda x + mu +- beta on the component's
  interval: c' = lambda c + mu, G' = lambda G, and a fresh symbol of radius beta (DeepZ);
- fresh symbols of given radii (a remainder, a rounding error, a perturbation);
- split along one symbol: the two halves e_k in [-1, 0] and [0, 1], each rescaled to
  [-1, 1]; their union is the zonotope.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

UNIT_ROUNDOFF = 2.0**-53


def gamma(n: int, unit: float = UNIT_ROUNDOFF) -> float:
    """Twice Higham's gamma_n = n u / (1 - n u): a bound on the relative error of a float sum
    or dot product of n terms, with room for the addition of a bias and fused operations."""
    return 2.0 * (n + 2) * unit / (1.0 - (n + 2) * unit)


@dataclass(frozen=True)
class Zonotope:
    """{centre + generators @ e : e in [-1, 1]^S}; centre (n,), generators (n, S)."""

    centre: Array
    generators: Array

    @property
    def radius(self) -> Array:
        """Half-widths of the interval hull, rounded outward.  -> (n,)"""
        r = np.abs(self.generators).sum(axis=1)
        return r * (1.0 + gamma(self.generators.shape[1])) + np.finfo(np.float64).tiny

    def bounds(self) -> tuple[Array, Array]:
        """The interval hull (lower, upper), each (n,), outward by one more rounding."""
        r = self.radius
        lo, hi = self.centre - r, self.centre + r
        pad = 2 * UNIT_ROUNDOFF * np.maximum(np.abs(lo), np.abs(hi))
        return lo - pad, hi + pad

    @property
    def symbols(self) -> int:
        return self.generators.shape[1]

    def widened(self, symbols: int) -> Zonotope:
        """The same set with zero columns for symbols it does not depend on yet."""
        extra = symbols - self.symbols
        if extra <= 0:
            return self
        return Zonotope(self.centre, np.pad(self.generators, ((0, 0), (0, extra))))

    def rows(self, index: slice | list[int] | NDArray[np.int64]) -> Zonotope:
        return Zonotope(self.centre[index], self.generators[index])


def stack(parts: list[Zonotope]) -> Zonotope:
    """Components of several zonotopes over the same symbols, one after the other."""
    symbols = max(p.symbols for p in parts)
    widened = [p.widened(symbols) for p in parts]
    return Zonotope(np.concatenate([p.centre for p in widened]), np.concatenate([p.generators for p in widened]))


def with_noise(z: Zonotope, radius: Array) -> Zonotope:
    """z plus a fresh symbol per component with a nonzero radius (n,), symbols appended."""
    radius = np.asarray(radius, dtype=np.float64)
    live = np.flatnonzero(radius > 0)
    if live.size == 0:
        return z
    fresh = np.zeros((z.centre.shape[0], live.size))
    fresh[live, np.arange(live.size)] = radius[live]
    return Zonotope(z.centre, np.concatenate([z.generators, fresh], axis=1))


def affine(z: Zonotope, weight: Array, bias: Array) -> Zonotope:
    """W z + b with the rounding of the products as fresh symbols.  W (m, n), b (m,)"""
    centre = weight @ z.centre + bias
    generators = weight @ z.generators
    magnitude = np.abs(weight) @ (np.abs(z.centre) + np.abs(z.generators).sum(axis=1)) + np.abs(bias)
    rounding = gamma(weight.shape[1] + z.symbols) * magnitude
    return with_noise(Zonotope(centre, generators), rounding)


def relaxed(z: Zonotope, slope: Array, offset_low: Array, offset_high: Array) -> Zonotope:
    """The image of z under any f with slope x + offset_low <= f(x) <= slope x + offset_high
    on z's interval hull, componentwise (n,) each."""
    mid, half = (offset_high + offset_low) / 2, (offset_high - offset_low) / 2
    centre = slope * z.centre + mid
    generators = slope[:, None] * z.generators
    magnitude = np.abs(slope) * (np.abs(z.centre) + np.abs(z.generators).sum(axis=1)) + np.abs(mid)
    return with_noise(Zonotope(centre, generators), half + gamma(2) * magnitude)


def clip_relaxation(lower: Array, upper: Array, floor: Array, ceiling: Array) -> tuple[Array, Array, Array]:
    """Slope and offsets enclosing clip(x, floor, ceiling) on [lower, upper] (each (n,)).

    The chord's slope, then the min and max of clip(x) - slope x, a piecewise linear function
    whose extremes are at the interval's ends or at a kink inside it (DeepZ's rule for ReLU,
    with two kinks). Inside both limits it is the identity, beyond one of them a constant."""
    f_lo, f_hi = np.clip(lower, floor, ceiling), np.clip(upper, floor, ceiling)
    width = upper - lower
    slope = np.where(width > 0, (f_hi - f_lo) / np.where(width > 0, width, 1.0), 0.0)
    points = np.clip(np.stack([lower, upper, floor, ceiling]), lower, upper)
    gaps = np.clip(points, floor, ceiling) - slope * points
    low, high = gaps.min(axis=0), gaps.max(axis=0)
    pad = gamma(2) * (np.abs(low) + np.abs(high) + np.abs(slope) * np.maximum(np.abs(lower), np.abs(upper)))
    return slope, low - pad, high + pad


def split(z: Zonotope, symbol: int) -> tuple[Zonotope, Zonotope]:
    """The two halves along one symbol: e_k = (e' -+ 1) / 2 with e' in [-1, 1]."""
    column = z.generators[:, symbol] / 2
    halves = []
    for sign in (-1.0, 1.0):
        generators = z.generators.copy()
        generators[:, symbol] = column
        halves.append(Zonotope(z.centre + sign * column, generators))
    # Halving and the centre shift round: a fresh symbol per component covers it.
    pad = 2 * UNIT_ROUNDOFF * (np.abs(z.centre) + np.abs(column))
    return with_noise(halves[0], pad), with_noise(halves[1], pad)


__all__ = ["Zonotope", "affine", "clip_relaxation", "gamma", "relaxed", "split", "stack", "with_noise"]
