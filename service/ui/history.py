"""What the history page shows of one policy name: per version (in version order), the figures
of its newest succeeded evaluation on one scenario (nominal ECT; per ε the strongest attack, its
ECT and degradation; the certified bounds and the radii where they were computed) as a table,
and as server-side SVG charts over the versions, one colour per attack as on every other page."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from markupsafe import Markup

from harvest_core.evaluation.report import Report
from harvest_wire.policy import version_order
from harvest_wire.report import NOMINAL
from service.ui.charts import NOMINAL_COLOR, Series, line_chart
from service.ui.views import attack_color, headline


@dataclass(frozen=True)
class Version:
    """One policy of the name, and the evaluation its figures come from (None: it has no
    succeeded evaluation on the scenario shown)."""

    policy_id: str
    version: str | None
    filename: str | None
    evaluation_id: str | None
    report: Report | None

    @property
    def label(self) -> str:
        return self.version if self.version is not None else "(no version)"


def in_order(versions: Sequence[Version]) -> list[Version]:
    """Oldest version first, as people number them ("1.9" before "1.10"; harvest_wire.policy.version_order),
    ties (and untagged versions) by upload order: ids sort by time."""
    return sorted(versions, key=lambda v: (version_order(v.version), v.policy_id))


def rows(versions: Sequence[Version]) -> list[dict[str, Any]]:
    """The table: one row per version, with its headline (views.headline: per ε, the strongest
    attack) and the report's nominal ECT, radii and optimality gap (None where absent)."""
    out = []
    for v in versions:
        r = v.report
        radius = None if r is None else r.robustness_radius
        out.append(
            {
                "version": v,
                "nominal": None if r is None else r.conditions[0],
                "headline": [] if r is None else headline(r),
                "radius": radius,
                "gap": None if r is None or r.reference is None else r.reference.optimality_gap,
            }
        )
    return out


def epsilons_of(versions: Sequence[Version]) -> list[float]:
    """Every attacked ε of any version's report, in order (the table's columns)."""
    return sorted({c.epsilon for v in versions if v.report is not None for c in v.report.conditions[1:]})


def charts(versions: Sequence[Version]) -> dict[str, Markup]:
    """The figures over the versions (x: the versions, in order): mean ECT, nominal and every
    (attack, ε) of the reports (the attack's colour; dashed below the attack's largest ε), and
    the robustness and certified radii where any version has them."""
    names = [v.label for v in versions]
    ect = [Series("nominal", NOMINAL_COLOR, _points(versions, NOMINAL, 0.0))]
    keys = sorted({(c.attack, c.epsilon) for v in versions if v.report for c in v.report.conditions[1:]})
    largest = {a: max(e for b, e in keys if b == a) for a, _ in keys}
    for attack, eps in keys:
        label = f"{attack} ε={eps:g}"
        ect.append(Series(label, attack_color(attack), _points(versions, attack, eps), dashed=eps < largest[attack]))
    figures = {
        "ect": line_chart(
            [s for s in ect if s.points],
            title="mean ECT per version",
            x_label="version",
            y_label="ECT (mean)",
            x_names=names,
            width=max(520, 70 * len(names)),
        )
    }
    radius, certified = [], []
    for i, v in enumerate(versions):
        found = None if v.report is None else v.report.robustness_radius
        if found is not None:
            radius.append((float(i), found.robustness_radius))
            if found.certified_radius is not None:
                certified.append((float(i), found.certified_radius))
    if radius:
        attacks = {v.report.robustness_radius.attack for v in versions if v.report and v.report.robustness_radius}
        hue = attack_color(attacks.pop()) if len(attacks) == 1 else NOMINAL_COLOR
        series = [Series("robustness radius", hue, radius)]
        if certified:
            series.append(Series("certified radius", hue, certified, dashed=True))
        figures["radius"] = line_chart(
            series, title="robustness radius per version", x_label="version", y_label="ε", x_names=names
        )
    return figures


def _points(versions: Sequence[Version], attack: str, epsilon: float) -> list[tuple[float, float]]:
    points = []
    for i, v in enumerate(versions):
        found = (
            None
            if v.report is None
            else next((c for c in v.report.conditions if c.attack == attack and c.epsilon == epsilon), None)
        )
        if found is not None:
            points.append((float(i), found.ect.mean))
    return points
