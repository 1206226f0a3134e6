"""Reading a report without reading JSON: the attack x epsilon table (`evaluate --summary`,
`report summary`, with each deterministic disruption's worst case) and PNG plots (`report
plot`): ECT vs epsilon per observation attack, the degradation under each disruption (SPEC
§6b: their epsilons mean steps, probabilities, fractions, not one axis), the sample (or worst
case) trajectories over the map, and per-target completion times."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError
from harvest_wire.report import NOMINAL

VERDICT_HELP = (
    "verdict: the gate's pass/FAIL for the condition when the report has a gate; otherwise 'worse' "
    "when its ECT CI95 lies entirely above the nominal one, 'better' entirely below, '~' when they overlap"
)


def _verdict(report: dict[str, Any], condition: dict[str, Any]) -> str:
    gate = report.get("gate")
    if gate:
        checks = [
            c for c in gate["checks"] if c["attack"] == condition["attack"] and c["epsilon"] == condition["epsilon"]
        ]
        if checks:
            return "pass" if all(c["passed"] for c in checks) else "FAIL"
    if condition["attack"] == NOMINAL:
        return "nominal"
    from harvest_core.evaluation.baseline import worse_than

    return worse_than(condition["ect"]["ci95"], report["conditions"][0]["ect"]["ci95"])


def worst_case_words(condition: dict[str, Any]) -> str:
    """A deterministic disruption's worst case in a few words (SPEC §6b), "" for the others."""
    worst = condition.get("worst_case")
    if not worst:
        return ""
    if "agent" in worst:
        return f"agent {worst['agent']} stops at step {worst['step']}"
    if "delay" in worst:
        return f"{worst['delay']} step{'' if worst['delay'] == 1 else 's'} late"
    if "factors" in worst:
        parts = []
        for name, f in worst["factors"].items():
            values = f if isinstance(f, list) else [f]
            parts.append(f"{name} x{'/'.join(f'{v:.4g}' for v in values)}")
        return ", ".join(parts)
    return f"ECT {worst['ect']:.3f}"


def summary_table(report: dict[str, Any]) -> str:
    """One row per condition: attack, epsilon, ECT mean [CI95], completion, degradation, verdict,
    when a deterministic disruption ran its worst case, and with a baseline its ECT and the change."""
    baseline = {(b["attack"], b["epsilon"]): b for b in (report.get("baseline") or {}).get("conditions", [])}
    header: tuple[str, ...] = ("attack", "epsilon", "ECT mean", "CI95", "completed", "degradation", "verdict")
    with_worst = any(c.get("worst_case") for c in report["conditions"])
    header += ("worst case",) if with_worst else ()
    if baseline:
        header += ("baseline ECT", "vs baseline", "")
    rows = [header]
    for c in report["conditions"]:
        low, high = c["ect"]["ci95"]
        row: tuple[str, ...] = (
            c["attack"],
            f"{c['epsilon']:g}",
            f"{c['ect']['mean']:.3f}",
            f"[{low:.3f}, {high:.3f}]",
            f"{c['completion_rate']:.0%}",
            f"{c['degradation']:+.1%}",
            _verdict(report, c),
            *((worst_case_words(c),) if with_worst else ()),
        )
        if baseline:
            b = baseline[(c["attack"], c["epsilon"])]
            row += (f"{b['baseline_ect_mean']:.3f}", f"{b['relative_delta']:+.1%}", b["verdict"])
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = [
        "  ".join(
            cell.ljust(w) if i in (0, len(header) - 1) else cell.rjust(w)
            for i, (cell, w) in enumerate(zip(r, widths, strict=True))
        ).rstrip()
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    gate = report.get("gate")
    tail = (
        f"{report['episodes']} episodes per condition, seed {report['seed']}, termination "
        f"{report.get('termination', 'data')}"
    )
    notes = []
    if baseline:
        tail += f"; baseline {report['baseline']['source']} (policy {report['baseline']['policy_sha256'][:12]})"
    if gate:
        from harvest_core.evaluation.gate import describe_thresholds

        failed = sum(not c["passed"] for c in gate["checks"])
        tail += "; gate " + ("passed" if gate["passed"] else f"FAILED ({failed} of {len(gate['checks'])} checks)")
        notes.append(f"gate: {describe_thresholds(gate.get('thresholds') or {})}")
    reference = report.get("reference")
    if reference:
        notes.append(reference_line(reference))
        if reference.get("warning"):
            notes.append(f"reference warning: {reference['warning']}")
    return "\n".join([*lines, tail, *notes]) + "\n"


def reference_line(reference: dict[str, Any]) -> str:
    """The nominal ECT against the best known plan and the proved bounds (both gaps)."""
    line = (
        f"reference: best known ECT {reference['best_known_ect']:.3f} (gap {reference['optimality_gap']:+.2%}); "
        f"simple lower bound {reference['lower_bound']:.3f} (gap <= {reference['lower_bound_gap']:+.2%})"
    )
    if reference.get("proved_lower_bound") is not None:
        line += (
            f"; proved lower bound {reference['proved_lower_bound']:.3f} "
            f"(gap <= {reference['proved_optimality_gap']:+.2%})"
        )
    return line


def compare_table(reports: list[dict[str, Any]], labels: list[str]) -> str:
    """Several policies' reports on one scenario side by side (issue 22: plain, smooth and
    robust): one row per (attack, epsilon) that any report has, one column per report, each cell
    the condition's mean ECT, its ratio to that report's own nominal mean, and the completion
    rate when it is below 100 %; '-' where a report lacks the condition.

    Raises:
        HarvestError: the reports are of different scenarios (scenario_sha256)."""
    if len({r.get("scenario_sha256") for r in reports}) > 1:
        raise HarvestError("the reports are of different scenarios (scenario_sha256 differs): nothing to compare")
    keys: list[tuple[str, float]] = []
    for report in reports:
        keys.extend(k for k in ((c["attack"], c["epsilon"]) for c in report["conditions"]) if k not in keys)

    def cell(report: dict[str, Any], key: tuple[str, float]) -> str:
        found = [c for c in report["conditions"] if (c["attack"], c["epsilon"]) == key]
        if not found:
            return "-"
        c, nominal = found[0], report["conditions"][0]["ect"]["mean"]
        done = "" if c["completion_rate"] >= 1 else f", {c['completion_rate']:.0%} done"
        return f"{c['ect']['mean']:.3f} ({c['ect']['mean'] / nominal:.2f}x{done})"

    rows = [("attack", "epsilon", *labels)]
    rows += [(attack, f"{eps:g}", *(cell(r, (attack, eps)) for r in reports)) for attack, eps in keys]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths, strict=True)))
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join([*lines, "mean ECT of each condition (its ratio to the report's own nominal ECT)"]) + "\n"


def _read_report(path: str) -> dict[str, Any]:
    try:
        report = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise HarvestError(f"cannot read report {path!r}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise HarvestError(f"report {path!r} is not JSON: {exc}") from None
    if not isinstance(report, dict) or not isinstance(report.get("conditions"), list) or not report["conditions"]:
        raise HarvestError(f"{path!r} is not a harvest evaluation report (no conditions)")
    return report


def plot_report(report: dict[str, Any], out: Path, scenario: Any = None) -> list[Path]:
    """Write ect_vs_epsilon.png, targets.png and (when the report has them) trajectories.png
    into `out`; the scenario, when given, adds targets and destinations to the map."""
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    conditions = report["conditions"]
    nominal = conditions[0]
    written = []

    from harvest_core.attacks import ATTACKS

    def observed(c: dict[str, Any]) -> bool:
        return c["attack"] not in ATTACKS or ATTACKS[c["attack"]].target == "observation"

    disrupted = [c for c in conditions[1:] if not observed(c)]
    fig, ax = plt.subplots(figsize=(6, 4))
    for attack in dict.fromkeys(c["attack"] for c in conditions[1:] if observed(c)):
        rows = [nominal] + sorted((c for c in conditions if c["attack"] == attack), key=lambda c: c["epsilon"])
        eps = [c["epsilon"] for c in rows]
        mean = [c["ect"]["mean"] for c in rows]
        err = [
            [m - c["ect"]["ci95"][0] for m, c in zip(mean, rows, strict=True)],
            [c["ect"]["ci95"][1] - m for m, c in zip(mean, rows, strict=True)],
        ]
        ax.errorbar(eps, mean, yerr=err, marker="o", capsize=3, label=attack)
    ax.axhline(nominal["ect"]["mean"], color="grey", linestyle=":", label="nominal")
    ax.set(xlabel="epsilon (L-inf budget)", ylabel="ECT (mean, CI95)", title="ECT under perturbation")
    ax.legend()
    fig.tight_layout()
    written.append(out / "ect_vs_epsilon.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    if disrupted:
        fig, ax = plt.subplots(figsize=(7, 0.8 + 0.4 * len(disrupted)))
        labels = [f"{c['attack']} {c['epsilon']:g}" for c in disrupted]
        values = [100 * c["degradation"] for c in disrupted]
        ax.barh(labels, values, color=["tab:red" if v > 0 else "tab:green" for v in values])
        ax.invert_yaxis()
        ax.axvline(0, color="grey", linewidth=0.8)
        ax.set(xlabel="degradation of mean ECT (%)", title="Disruptions (SPEC §6b)")
        fig.tight_layout()
        written.append(out / "disruptions.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    n_targets = len(nominal["target_completion_time_mean"])
    width = 0.8 / len(conditions)
    for i, c in enumerate(conditions):
        xs = [t + (i - (len(conditions) - 1) / 2) * width for t in range(n_targets)]
        ax.bar(xs, c["target_completion_time_mean"], width, label=f"{c['attack']} {c['epsilon']:g}")
    ax.set_xticks(range(n_targets), [f"target {t}" for t in range(n_targets)])
    ax.set(ylabel="mean completion time", title="Per-target completion time")
    ax.legend(fontsize="small")
    fig.tight_layout()
    written.append(out / "targets.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    with_paths = [c for c in conditions if c.get("sample_trajectory")]
    if with_paths:
        cols = min(3, len(with_paths))
        rows_n = -(-len(with_paths) // cols)
        fig, axes = plt.subplots(rows_n, cols, figsize=(4 * cols, 4 * rows_n), squeeze=False)
        for ax, c in zip(axes.flat, with_paths, strict=False):
            # A failure's worst episode has its own path; elsewhere the sample is the worst case.
            worst = c.get("worst_case") or {}
            path = worst.get("trajectory") or c["sample_trajectory"]
            positions = path["positions"]  # (N+1, M, 2)
            for j in range(len(positions[0])):
                xs, ys = [p[j][0] for p in positions], [p[j][1] for p in positions]
                ax.plot(xs, ys, marker=".", markersize=3, label=f"agent {j}")
                ax.plot(xs[0], ys[0], "k^", markersize=5)
            if scenario is not None:
                for t, target in enumerate(scenario.targets):
                    ax.scatter(*target.position, s=40 + 20 * target.data, marker="s", color="tab:red", alpha=0.6)
                    ax.annotate(str(t), target.position, textcoords="offset points", xytext=(4, 4), fontsize=8)
                for agent in scenario.agents:
                    ax.plot(*agent.final, "k*", markersize=9)
                if scenario.bounds is not None:
                    # a zero-width axis (min = max: the agents fly on a line) gets a unit margin
                    (x0, x1), (y0, y1) = ((lo - (lo == hi), hi + (lo == hi)) for lo, hi in scenario.bounds)
                    ax.set(xlim=(x0, x1), ylim=(y0, y1))
            ax.set_aspect("equal")
            title = f"{c['attack']} eps {c['epsilon']:g}: {len(positions) - 1} steps"
            if worst:
                title += f"\nworst case: {worst_case_words(c)}"
                if "agent" in worst and worst["step"] - 1 < len(positions):
                    stop = positions[worst["step"] - 1][worst["agent"]]
                    ax.plot(*stop, "rx", markersize=10, markeredgewidth=2)
            ax.set_title(title, fontsize=9)
        for ax in list(axes.flat)[len(with_paths) :]:
            ax.axis("off")
        axes.flat[0].legend(fontsize="small")
        fig.suptitle(
            "Sample trajectory (episode 0; a disruption's worst case); squares: targets, stars: destinations, "
            "x: where a drone stopped",
            fontsize=9,
        )
        fig.tight_layout()
        written.append(out / "trajectories.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written


def cmd_report_summary(args: argparse.Namespace) -> int:
    reports = [_read_report(path) for path in args.report]
    if len(reports) == 1:
        sys.stdout.write(summary_table(reports[0]))
    else:
        sys.stdout.write(compare_table(reports, [Path(path).stem for path in args.report]))
    return 0


def cmd_report_plot(args: argparse.Namespace) -> int:
    from harvest_core.sim.scenario import load_scenario

    report = _read_report(args.report)
    scenario = load_scenario(args.scenario) if args.scenario else None
    if scenario is not None:
        from harvest_core.sim.scenario import scenario_sha256

        if scenario_sha256(scenario) != report.get("scenario_sha256"):
            raise HarvestError("--scenario is not the scenario this report was made with (scenario_sha256 differs)")
    for path in plot_report(report, Path(args.out), scenario):
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    report = subparsers.add_parser("report", help="read an evaluation report: a table or PNG plots")
    rsub = report.add_subparsers(dest="report_command", metavar="SUBCOMMAND")
    p = rsub.add_parser(
        "summary",
        help="the attack x epsilon table; of several reports, side by side",
        description=VERDICT_HELP + ". With several reports (policies evaluated on one scenario, e.g. plain, smooth "
        "and robust), one column per report: each condition's mean ECT and its ratio to that report's nominal.",
    )
    p.add_argument("report", nargs="+", help="report JSON (from `harvest evaluate --out`); several to compare")
    p.set_defaults(func=cmd_report_summary)
    p = rsub.add_parser(
        "plot",
        help="write PNGs: ECT vs epsilon, trajectories, per-target times",
        description="Writes ect_vs_epsilon.png, targets.png and trajectories.png (unless the report was made with "
        "--no-trajectory) into --out.",
    )
    p.add_argument("report", help="report JSON (from `harvest evaluate --out`)")
    p.add_argument("--out", required=True, help="folder for the PNGs (created if missing)")
    p.add_argument(
        "--scenario", help="the report's scenario (file or preset:NAME): draws targets and destinations on the map"
    )
    p.set_defaults(func=cmd_report_plot)
