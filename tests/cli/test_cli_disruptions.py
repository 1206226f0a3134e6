"""Disruptions (SPEC §6b) on the command line: bad input exits 2 with one line naming the field."""

from __future__ import annotations

import pytest

from harvest_cli.main import main

BASE = ["evaluate", "--scenario", "preset:paper-4-targets", "--policy", "policies/paper-4-targets.safetensors"]


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--attack", "delay", "--epsilon", "1.5"], "epsilons[0]"),
        (["--attack", "delay", "--attack-epsilons", '{"delay": [0]}'], "attack_epsilons.delay[0]"),
        (["--attack", "dropout", "--epsilon", "1"], "probability"),
        (["--attack", "environment-worst", "--epsilon", "1"], "half-width"),
        (["--attack", "failure", "--epsilon", "0"], "fraction"),
        (["--attack", "failure", "--epsilon", "1.2"], "epsilons[0]"),  # over the CLI's limit or not a fraction
        (
            [
                "--attack",
                "environment-uniform",
                "--epsilon",
                "0.1",
                "--attack-settings",
                '{"environment-uniform": {"parameters": ["wind"]}}',
            ],
            "parameters",
        ),
        (
            ["--attack", "uniform", "--epsilon", "0.1", "--attack-settings", '{"uniform": {"components": "agent:3"}}'],
            "agent:3",
        ),
        (
            ["--attack", "failure", "--epsilon", "0.5", "--attack-settings", '{"failure": {"components": "data"}}'],
            "no components",
        ),
    ],
)
def test_bad_disruption_input_exits_2_with_one_line(capsys, extra, words) -> None:
    code = main([*BASE, *extra, "--episodes", "1", "--quiet"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("harvest: error: "), err
    assert words in lines[0], lines[0]


def test_summary_names_the_worst_case(capsys) -> None:
    code = main(
        [*BASE, "--attack", "failure", "--epsilon", "0.5", "--episodes", "2", "--quiet", "--summary", "--no-trajectory"]
    )
    _, err = capsys.readouterr()
    assert code == 0
    assert "worst case" in err and "stops at step" in err


def test_report_plot_draws_the_disruptions_and_the_worst_case(capsys, tmp_path) -> None:
    report = tmp_path / "r.json"
    argv = [*BASE, "--attack", "uniform", "failure", "--epsilon", "0.05", "--attack-epsilons", '{"failure": [0.5]}']
    assert main([*argv, "--episodes", "2", "--quiet", "--out", str(report)]) == 0
    capsys.readouterr()
    assert (
        main(["report", "plot", str(report), "--out", str(tmp_path / "png"), "--scenario", "preset:paper-4-targets"])
        == 0
    )
    written = capsys.readouterr().out.split()
    assert any(w.endswith("disruptions.png") for w in written)
    assert all(
        (tmp_path / "png" / name).read_bytes().startswith(b"\x89PNG")
        for name in ("disruptions.png", "trajectories.png")
    )
