"""SPEC §8: `harvest presets` and `harvest simulate` (in-process, capsys)."""

from __future__ import annotations

import json
import math
import sys

import pytest

from harvest_core.sim.scenario import PRESETS
from tests.cli.cli_calls import assert_one_line_error, run

SIMULATE_KEYS = {
    "steps",
    "completed",
    "ect",
    "hover_time",
    "travel_time",
    "target_completion_times",
    "target_estimated",
    "collected",
    "positions",
}


# ---------------------------------------------------------------------------- presets


def test_presets_lists_both(capsys) -> None:
    code, out, err = run(capsys, "presets")
    assert code == 0 and err == ""
    assert "preset:paper-4-targets" in out and "preset:paper-5-targets" in out


def test_presets_json_is_the_scenarios(capsys) -> None:
    code, out, _ = run(capsys, "presets", "--json")
    assert code == 0
    assert json.loads(out) == {name: s.model_dump(mode="json") for name, s in PRESETS.items()}


# --------------------------------------------------------------------------- simulate


def test_simulate_prints_the_spec_keys_and_hovers_beyond_the_actions(capsys, tiny_file, tmp_path) -> None:
    actions = tmp_path / "a.json"
    actions.write_text(json.dumps([[[1.0, 0.0]]]))  # one move onto the target, then hover
    code, out, err = run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(actions))
    assert code == 0 and err == ""
    result = json.loads(out)
    assert set(result) == SIMULATE_KEYS
    assert result["completed"] is True
    assert result["steps"] > 1  # finished by hovering after the list ran out
    assert all(p == [[0.0, 0.0]] for p in result["positions"][1:])
    assert len(result["positions"]) == len(result["collected"]) == result["steps"] + 1
    assert result["collected"][-1] == [5.0]
    assert result["ect"] == pytest.approx(result["steps"], abs=1e-12)
    assert result["target_estimated"] == [False]


def test_simulate_stops_when_done(capsys, tiny_file, tmp_path) -> None:
    actions = tmp_path / "a.json"
    actions.write_text(json.dumps([[[1.0, 0.0]]] + [[[0.0, 0.0]]] * 25 + [[[1.0, math.pi]]] * 4))
    code, out, _ = run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(actions))
    result = json.loads(out)
    assert code == 0
    assert result["completed"] is True
    assert result["steps"] < 26  # the moves away at the end never ran
    assert result["positions"][-1] == [[0.0, 0.0]]


def test_simulate_from_stdin_on_a_preset(capsys, monkeypatch) -> None:
    import io

    monkeypatch.setattr(sys, "stdin", io.StringIO(json.dumps([[[1, 0], [1, 0], [1, 0]]])))
    code, out, _ = run(capsys, "simulate", "--scenario", "preset:paper-5-targets", "--actions", "-")
    assert code == 0
    result = json.loads(out)
    assert result["steps"] == 100 and result["completed"] is False
    assert result["positions"][1] == [[1.0, 0.0]] * 3


@pytest.mark.parametrize(
    "actions",
    ['{"not": "a list"}', "[[[1, 0], [1, 0]]]", '[[[1, "x"]]]', "[[[NaN, 0]]]", "not json"],
)
def test_simulate_bad_actions_is_one_line(capsys, tiny_file, tmp_path, actions: str) -> None:
    path = tmp_path / "a.json"
    path.write_text(actions)
    assert_one_line_error(*run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(path)))


def test_simulate_missing_actions_file(capsys, tiny_file, tmp_path) -> None:
    assert_one_line_error(
        *run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(tmp_path / "none.json")), "cannot read"
    )


@pytest.mark.parametrize(
    "content", [b"\xff\xfe not utf-8", b"[" * 100_000 + b"]" * 100_000], ids=["not-utf8", "deeply-nested"]
)
def test_bad_actions_file_is_one_line(capsys, tmp_path, content: bytes) -> None:
    actions = tmp_path / "actions.json"
    actions.write_bytes(content)
    code, out, err = run(capsys, "simulate", "--scenario", "preset:paper-4-targets", "--actions", str(actions))
    assert_one_line_error(code, out, err, "actions file")
