"""SPEC §8: `harvest policy init` and `harvest policy inspect` (in-process, capsys)."""

from __future__ import annotations

import json

import pytest

from harvest_core.policies.bundle import load_bundle
from tests.cli.cli_calls import assert_one_line_error, run

# ---------------------------------------------------------------------- policy init/inspect


def test_policy_init_then_inspect(capsys, tmp_path) -> None:
    path = tmp_path / "sub" / "p.safetensors"
    code, out, err = run(
        capsys,
        "policy",
        "init",
        "--scenario",
        "preset:paper-5-targets",
        "--out",
        str(path),
        "--hidden",
        "32",
        "16",
        "--activation",
        "relu",
        "--action-head",
        "unit_squash",
        "--seed",
        "5",
    )
    assert code == 0 and err == ""
    made = json.loads(out)
    assert made["out"] == str(path)
    code, out, err = run(capsys, "policy", "inspect", str(path))
    assert code == 0 and err == ""
    info = json.loads(out)
    assert info["sha256"] == made["sha256"] == load_bundle(path).sha256
    assert (
        info["manifest"]
        == made["manifest"]
        == {
            "format_version": 1,
            "n_agents": 3,
            "n_targets": 5,
            "hidden": [32, 16],
            "activation": "relu",
            "action_head": "unit_squash",
        }
    )
    assert info["tensors"]["actor.0.weight"] == {"shape": [32, 11], "dtype": "F32"}
    assert info["tensors"]["actor.2.weight"] == {"shape": [6, 16], "dtype": "F32"}
    assert info["tensors"]["obs_scale"]["shape"] == [11]


def test_policy_init_is_deterministic_per_seed(capsys, tmp_path) -> None:
    a, b, c = (tmp_path / f"{n}.safetensors" for n in "abc")
    for path, seed in ((a, "1"), (b, "1"), (c, "2")):
        assert (
            run(capsys, "policy", "init", "--scenario", "preset:paper-4-targets", "--out", str(path), "--seed", seed)[0]
            == 0
        )
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()


def test_policy_init_unknown_preset_and_bad_hidden(capsys, tmp_path) -> None:
    assert_one_line_error(
        *run(capsys, "policy", "init", "--scenario", "preset:paper-6-targets", "--out", str(tmp_path / "p")),
        "unknown preset",
    )
    assert_one_line_error(
        *run(
            capsys,
            "policy",
            "init",
            "--scenario",
            "preset:paper-4-targets",
            "--out",
            str(tmp_path / "p"),
            "--hidden",
            "0",
        ),
        "hidden",
    )


@pytest.mark.parametrize("hidden", [["5000"], ["0"], ["8"] * 17])
def test_policy_init_refuses_bad_hidden_sizes_in_one_line(capsys, tmp_path, hidden: list[str]) -> None:
    code, out, err = run(
        capsys,
        "policy",
        "init",
        "--scenario",
        "preset:paper-4-targets",
        "--out",
        str(tmp_path / "p.safetensors"),
        "--hidden",
        *hidden,
    )
    assert_one_line_error(code, out, err, "--hidden")
