"""`evaluate --summary` / `--no-trajectory`, `report summary` and `report plot`."""

from __future__ import annotations

import json

import pytest

from harvest_cli.main import main
from harvest_cli.report_commands import summary_table
from harvest_core.sim.scenario import PRESETS

PNG = b"\x89PNG\r\n\x1a\n"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def evaluated(capsys, tmp_path):
    """A 6-step paper-4-targets, a fresh policy, nominal + uniform at two epsilons, 3 episodes."""
    scenario = tmp_path / "s.json"
    scenario.write_text(json.dumps({**PRESETS["paper-4-targets"].model_dump(mode="json"), "max_steps": 6}))
    policy = tmp_path / "p.safetensors"
    assert run(capsys, "policy", "init", "--scenario", str(scenario), "--out", str(policy), "--hidden", "8")[0] == 0
    report = tmp_path / "report.json"
    argv = [
        "evaluate",
        "--scenario",
        str(scenario),
        "--policy",
        str(policy),
        "--attack",
        "uniform",
        "--epsilon",
        "0.05",
        "0.1",
        "--episodes",
        "3",
        "--out",
        str(report),
    ]
    return scenario, policy, report, argv


def test_summary_table_on_stderr_and_no_trajectory(capsys, evaluated) -> None:
    _, _, report_path, argv = evaluated
    code, out, err = run(capsys, *argv, "--summary", "--no-trajectory")
    assert code == 0
    report = json.loads(out)
    assert all("sample_trajectory" not in c for c in report["conditions"])
    assert json.loads(report_path.read_text()) == report
    table = summary_table(report)
    assert table in err  # after the progress lines
    lines = table.splitlines()
    assert lines[0].split() == ["attack", "epsilon", "ECT", "mean", "CI95", "completed", "degradation", "verdict"]
    assert [line.split()[0] for line in lines[2:5]] == ["none", "uniform", "uniform"]
    assert lines[2].split()[-1] == "nominal" and lines[3].split()[1] == "0.05"
    assert "3 episodes per condition" in lines[-1]
    # The same table from the file; per-condition progress labels on stderr.
    assert run(capsys, "report", "summary", str(report_path))[1] == table
    assert "evaluate uniform eps 0.1 (3/3)" in err


def test_summary_verdict_follows_the_gate(capsys, evaluated) -> None:
    _, _, _, argv = evaluated
    code, out, _ = run(capsys, *argv, "--quiet", "--gate", '{"max_degradation": -0.99}')
    assert code == 1  # an impossible gate: every condition it checks fails
    report = json.loads(out)
    checked = {(c["attack"], c["epsilon"]) for c in report["gate"]["checks"]}
    table = summary_table(report)
    rows = table.splitlines()[2 : 2 + len(report["conditions"])]
    for row, condition in zip(rows, report["conditions"], strict=True):
        key = (condition["attack"], condition["epsilon"])
        assert row.split()[-1] == ("FAIL" if key in checked else "nominal"), row
    failed = len(report["gate"]["checks"])
    assert len(checked) >= 2 and f"gate FAILED ({failed} of {failed} checks)\n" in table
    assert table.endswith("gate: max_degradation -0.99 (ECT judged by the upper 95% bound)\n")


def test_report_plot_writes_pngs(capsys, evaluated, tmp_path) -> None:
    scenario, _, report_path, argv = evaluated
    assert run(capsys, *argv, "--quiet")[0] == 0
    out_dir = tmp_path / "plots" / "new"
    code, out, err = run(capsys, "report", "plot", str(report_path), "--out", str(out_dir), "--scenario", str(scenario))
    assert code == 0, err
    names = sorted(p.rsplit("/", 1)[-1] for p in out.split())
    assert names == ["ect_vs_epsilon.png", "targets.png", "trajectories.png"]
    for name in names:
        assert (out_dir / name).read_bytes()[:8] == PNG
    code, _, err = run(
        capsys, "report", "plot", str(report_path), "--out", str(out_dir), "--scenario", "preset:paper-5-targets"
    )
    assert code == 2 and "scenario_sha256" in err
    code, _, err = run(capsys, "report", "plot", str(scenario), "--out", str(out_dir))
    assert code == 2 and "not a harvest evaluation report" in err


def test_summary_shows_both_gaps_when_the_report_has_a_reference(capsys, evaluated) -> None:
    _, _, report_path, argv = evaluated
    assert run(capsys, *argv, "--quiet")[0] == 0
    report = json.loads(report_path.read_text())
    report["reference"] = {
        "lower_bound": 10.63,
        "best_known_ect": 13.961,
        "best_known_source": "planner",
        "optimality_gap": 0.0006,
        "lower_bound_gap": 0.314,
        "proved_lower_bound": 13.698,
        "proved_optimality_gap": 0.0198,
    }
    last = summary_table(report).splitlines()[-1]
    assert last.startswith("reference: best known ECT 13.961 (gap +0.06%)")
    assert "simple lower bound 10.630 (gap <= +31.40%)" in last
    assert last.endswith("proved lower bound 13.698 (gap <= +1.98%)")
    del report["reference"]["proved_lower_bound"], report["reference"]["proved_optimality_gap"]
    assert "proved" not in summary_table(report).splitlines()[-1]


def test_summary_of_several_reports_puts_them_side_by_side(capsys, evaluated, tmp_path) -> None:
    """`report summary A B`: one column per report, each cell its own mean and ratio to its nominal."""
    _, _, report_path, argv = evaluated
    assert run(capsys, *argv)[0] == 0
    report = json.loads(report_path.read_text())
    other = json.loads(json.dumps(report))
    other["conditions"] = other["conditions"][:2]  # no uniform 0.1: '-' there
    for c in other["conditions"]:
        c["ect"]["mean"] *= 2
    second = tmp_path / "robust.json"
    second.write_text(json.dumps(other))
    code, out, _ = run(capsys, "report", "summary", str(report_path), str(second))
    assert code == 0
    lines = out.splitlines()
    assert lines[0].split() == ["attack", "epsilon", "report", "robust"]
    cells = {tuple(line.split()[:2]): line for line in lines[2:-1]}
    uniform = report["conditions"][1]
    ratio = uniform["ect"]["mean"] / report["conditions"][0]["ect"]["mean"]
    mean = f"{uniform['ect']['mean']:.3f} ({ratio:.2f}x"
    assert mean in cells[("uniform", "0.05")]
    assert f"{2 * uniform['ect']['mean']:.3f} ({ratio:.2f}x" in cells[("uniform", "0.05")]  # its own nominal
    assert cells[("uniform", "0.1")].rstrip().endswith("-")
    other["scenario_sha256"] = "0" * 64
    second.write_text(json.dumps(other))
    code, _, err = run(capsys, "report", "summary", str(report_path), str(second))
    assert code == 2 and "different scenarios" in err
