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


def _report_with(*conditions: tuple[str, float, float]):
    from harvest_core.evaluation.report import Report
    from tests.workers.fake_jobs import report_like

    data = report_like("test")
    nominal = data["conditions"][0]
    for attack, eps, mean in conditions:
        ect = {**nominal["ect"], "mean": mean, "ci95": [mean - 1, mean + 1]}
        data["conditions"].append(
            {**nominal, "attack": attack, "epsilon": eps, "ect": ect, "degradation": mean / 10 - 1}
        )
    return Report.model_validate(data)


def test_one_colour_per_attack_on_every_chart_and_eight_series_apart() -> None:
    from harvest_core.attacks import ATTACK_NAMES
    from service.ui.views import attack_color, compare_charts, evaluation_charts

    attacks = [a for a in ATTACK_NAMES if a != "none"]
    assert len({attack_color(a) for a in attacks} | {attack_color("none")}) == len(attacks) + 1
    report = _report_with(("pgd", 0.05, 12.0), ("uniform", 0.05, 11.0))
    scenario = PRESETS["paper-4-targets"].model_dump(mode="json")
    charts = evaluation_charts(report, scenario, 0)
    for name in ("ect", "completion", "targets"):
        # The same attack, the same colour, in each chart of the page.
        assert attack_color("pgd") in charts[name] and attack_color("uniform") in charts[name], name
    # Compare: 2 evaluations x 4 attacks = 8 series, one colour per attack, dashed for the second.
    four = _report_with(*[(a, 0.05, 11.0 + i) for i, a in enumerate(attacks[:4])])
    compared = str(compare_charts([("a", four), ("b", four)])["ect"])
    assert all(attack_color(a) in compared for a in attacks[:4])
    assert compared.count('stroke-dasharray="6 4"') == 4  # the second evaluation's 4 lines


def test_the_headline_names_the_strongest_attack_per_epsilon() -> None:
    from service.ui.views import headline

    report = _report_with(("uniform", 0.05, 11.0), ("pgd", 0.05, 13.0), ("uniform", 0.1, 15.0), ("pgd", 0.1, 14.0))
    rows = headline(report)
    assert [(r["epsilon"], r["attack"], r["ect"].mean, r["attacks"]) for r in rows] == [
        (0.05, "pgd", 13.0, 2),
        (0.1, "uniform", 15.0, 2),
    ]
