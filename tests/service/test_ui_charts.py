"""The dashboard's chart arithmetic: the range ring is where SPEC §2's rate is 0.01, ticks are
round and readable, and data text is escaped."""

from __future__ import annotations

import math

import pytest
import torch

from harvest_core.sim.channel import rate
from harvest_core.sim.scenario import PRESETS
from service.ui.charts import (
    MIN_RATE,
    Series,
    _tick_labels,
    coverage_radius,
    line_chart,
    nice_ticks,
)


@pytest.mark.parametrize("target", PRESETS["paper-5-targets"].targets)
def test_range_ring_is_where_the_rate_is_min_rate(target) -> None:
    height = PRESETS["paper-5-targets"].height
    r = coverage_radius(target.bandwidth, target.k, height)
    at = torch.tensor([[target.position[0] + r, target.position[1]]], dtype=torch.float64)
    value = rate(
        at,
        torch.tensor([target.position], dtype=torch.float64),
        torch.tensor([target.bandwidth], dtype=torch.float64),
        torch.tensor([target.k], dtype=torch.float64),
        height,
    )
    assert math.isclose(float(value), MIN_RATE, rel_tol=1e-9)
    assert coverage_radius(1.0, 1e-6, 10.0) == 0.0  # never reaches the rate: no ring


def test_ticks() -> None:
    assert nice_ticks(0.0, 0.05) == [0.0, 0.01, 0.02, 0.03, 0.04, 0.05]
    assert _tick_labels(nice_ticks(31.49, 31.53)) == ["31.49", "31.50", "31.51", "31.52", "31.53"]
    assert nice_ticks(3.0, 3.0) == [3.0]


def test_labels_are_escaped() -> None:
    svg = str(
        line_chart(
            [Series("<script>x</script>", "#000", [(0.0, 1.0), (0.1, 2.0)])], title="t", x_label="ε", y_label="y"
        )
    )
    assert "<script>" not in svg and "&lt;script&gt;" in svg
