"""What the dashboard's pages show of an evaluation, built from its SPEC §7 report: the
paper's figures (ECT and completion against ε per observation attack, trajectories over the
map as in Figs. 3-4, per-target completion times as in Fig. 5) and the mean ECT under each
disruption (SPEC §6b: a delay's ε counts steps, a failure's a fraction of the mission, so they
get bars, not a shared ε axis) as server-side SVG. A deterministic disruption's map shows its
worst case."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import Any

from markupsafe import Markup

from harvest_core.attacks import ATTACK_NAMES, ATTACKS
from harvest_core.evaluation.report import Condition, Report
from harvest_wire.report import NOMINAL, condition_label
from service.ui.charts import NOMINAL_COLOR, PALETTE, Series, bar_chart, line_chart, trajectory_map


def attack_color(attack: str) -> str:
    """One colour per attack on every chart of every page (its place in the registry), grey for
    the nominal condition."""
    if attack == NOMINAL:
        return NOMINAL_COLOR
    names = [a for a in ATTACK_NAMES if a != NOMINAL]
    index = names.index(attack) if attack in names else len(names) + sum(map(ord, attack))
    return PALETTE[index % len(PALETTE)]


def headline(report: Report) -> list[dict[str, Any]]:
    """The answer to "how robust?" per ε: the strongest attack (largest mean ECT) at that ε,
    its ECT and degradation, and the largest certified action-shift and worst-case ECT bounds there
    (SPEC §6, §6c; None where none was computed)."""
    by_eps: dict[float, list[Condition]] = defaultdict(list)
    for c in report.conditions[1:]:
        by_eps[c.epsilon].append(c)
    rows = []
    for eps in sorted(by_eps):
        strongest = max(by_eps[eps], key=lambda c: c.ect.mean)
        certified = [c.certified_action_shift_max for c in by_eps[eps] if c.certified_action_shift_max is not None]
        proved_ect = [c.certified_ect_max for c in by_eps[eps] if c.certified_ect_max is not None]
        rows.append(
            {
                "epsilon": eps,
                "attack": strongest.attack,
                "color": attack_color(strongest.attack),
                "ect": strongest.ect,
                "degradation": strongest.degradation,
                "completion_rate": strongest.completion_rate,
                "attacks": len(by_eps[eps]),
                "certified_action_shift": max(certified) if certified else None,
                "certified_ect": max(proved_ect) if proved_ect else None,
            }
        )
    return rows


def disrupts(condition: Condition) -> bool:
    """A condition of a disruption (SPEC §6b), whose ε is no L∞ budget on the observation."""
    attack = ATTACKS.get(condition.attack)
    return attack is not None and attack.target != "observation"


def by_attack(report: Report) -> dict[str, list[Condition]]:
    """Observation attacks' conditions per attack, by ε, each curve starting at the nominal (ε = 0)."""
    nominal = report.conditions[0]
    curves: dict[str, list[Condition]] = defaultdict(list)
    for c in report.conditions[1:]:
        if not disrupts(c):
            curves[c.attack].append(c)
    return {a: [nominal, *sorted(cs, key=lambda c: c.epsilon)] for a, cs in curves.items()} or {NOMINAL: [nominal]}


def _ect_series(label: str, hue: str, conditions: Sequence[Condition], dashed: bool = False) -> Series:
    return Series(
        label,
        hue,
        [(c.epsilon, c.ect.mean) for c in conditions],
        band=[(c.epsilon, c.ect.ci95[0], c.ect.ci95[1]) for c in conditions],
        dashed=dashed,
    )


def _completion_series(label: str, hue: str, conditions: Sequence[Condition], dashed: bool = False) -> Series:
    return Series(label, hue, [(c.epsilon, c.completion_rate) for c in conditions], dashed=dashed)


def _bracket_series(report: Report, hue: str) -> list[Series]:
    """SPEC §6c's bracket as a band over ε: from the strongest attack's worst episode up to the
    certified worst-case ECT, where it was proved (components "all"; nominal at ε = 0)."""
    summary = report.certified_ect
    nominal = report.conditions[0]
    if summary is None or nominal.certified_ect_max is None:
        return []
    band = [(0.0, nominal.ect.max, nominal.certified_ect_max)]
    for b in sorted(summary.worst_case_bracket, key=lambda b: b.epsilon):
        low, high = b.bracket
        if b.components == "all" and low is not None and high is not None:
            band.append((b.epsilon, low, high))
    return [
        Series(
            "certified worst case (band: strongest attack to bound)",
            hue,
            [(x, hi) for x, _, hi in band],
            band=band,
            dashed=True,
        )
    ]


def evaluation_charts(report: Report, scenario: dict[str, Any], attacked: int) -> dict[str, Markup]:
    """The evaluation page's four figures; `attacked` picks the condition whose sample path
    is drawn against the nominal one (an index into report.conditions, 0 = nominal only)."""
    curves = by_attack(report)
    ect = [_ect_series(a, attack_color(a), cs) for a, cs in curves.items()]
    ect += _bracket_series(report, PALETTE[len(PALETTE) - 1])
    done = [_completion_series(a, attack_color(a), cs) for a, cs in curves.items()]
    nominal = report.conditions[0]
    paths = [("nominal", False, nominal.sample_trajectory.positions)]
    if 0 < attacked < len(report.conditions):
        c = report.conditions[attacked]
        worst = c.worst_case.trajectory if c.worst_case is not None else None
        if worst is not None:  # a failure's worst episode (elsewhere the sample is the worst case)
            paths.append((f"{c.short_label} (worst case)", True, worst.positions))
        else:
            paths.append((c.short_label, True, c.sample_trajectory.positions))
    # Fig. 5: nominal and, per attack, its largest ε (a bar per condition would be unreadable).
    shown = [nominal] + [cs[-1] for a, cs in curves.items() if a != NOMINAL]
    groups = [(c.short_label, attack_color(c.attack), c.target_completion_time_mean) for c in shown]
    names = [f"T{i + 1}" for i in range(len(nominal.target_completion_time_mean))]
    charts = {
        **_curves(ect, done, "mean ECT with its 95% interval against ε", "completion rate against ε"),
        "map": trajectory_map(scenario, paths, title="sample trajectories over the scenario map"),
        "targets": bar_chart(names, groups, title="mean completion time per target", y_label="completion time"),
    }
    disrupted = [c for c in report.conditions[1:] if disrupts(c)]
    if disrupted:
        charts["disruptions"] = bar_chart(
            [c.short_label for c in [nominal, *disrupted]],
            [("mean ECT", PALETTE[0], [c.ect.mean for c in [nominal, *disrupted]])],
            title="mean ECT under each disruption",
            y_label="ECT (mean)",
            x_label="condition",
            width=max(520, 90 * (len(disrupted) + 1)),
        )
    return charts


def compare_charts(reports: Sequence[tuple[str, Report]]) -> dict[str, Markup]:
    """The evaluations on one chart: the attack's colour (as on the evaluation page), solid for
    the first evaluation and dashed for the second (and so on, alternating)."""
    ect: list[Series] = []
    done: list[Series] = []
    for i, (name, report) in enumerate(reports):
        for attack, cs in by_attack(report).items():
            ect.append(_ect_series(f"{name} · {attack}", attack_color(attack), cs, dashed=i % 2 == 1))
            done.append(_completion_series(f"{name} · {attack}", attack_color(attack), cs, dashed=i % 2 == 1))
    return _curves(ect, done, "mean ECT against ε, all evaluations", "completion rate against ε, all evaluations")


def _curves(ect: list[Series], done: list[Series], ect_title: str, completion_title: str) -> dict[str, Markup]:
    """The two charts against ε of the evaluation and compare pages: mean ECT, completion rate."""
    return {
        "ect": line_chart(ect, title=ect_title, x_label="ε (L∞ budget)", y_label="ECT (mean, 95% CI)"),
        "completion": line_chart(
            done, title=completion_title, x_label="ε (L∞ budget)", y_label="completion rate", y_range=(0.0, 1.05)
        ),
    }


def side_by_side(reports: Sequence[Report]) -> list[tuple[str, list[Condition | None]]]:
    """Rows of the compare table: every (attack, ε) of any report, with each report's condition
    (None where it has none), e.g. a plain, a smooth and a robust policy on one scenario."""
    indexes = [{(c.attack, c.epsilon): c for c in report.conditions} for report in reports]
    keys = list(dict.fromkeys(k for index in indexes for k in index))
    return [(condition_label(*k, short=True), [index.get(k) for index in indexes]) for k in keys]
