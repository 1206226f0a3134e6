"""The shipped policies (policies/, SPEC v2 "data" rule) meet the bounds of their issue, by the
measure users see: `harvest evaluate --episodes 1` (deterministic nominal ECT)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harvest_cli.main import main

POLICIES = Path(__file__).resolve().parents[2] / "policies"
# preset: (required bound on the plain policy's nominal ECT, what it measured when shipped)
BOUNDS = {"paper-4-targets": (15.2, 13.9699), "paper-5-targets": (13.0, 12.0358)}


def nominal(capsys: pytest.CaptureFixture[str], preset: str, path: Path) -> dict:
    assert main(["evaluate", "--scenario", f"preset:{preset}", "--policy", str(path), "--episodes", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["termination"] == "data"
    return report["conditions"][0]


@pytest.mark.parametrize("preset", list(BOUNDS))
def test_shipped_plain_and_smooth_policies_meet_their_bounds(preset: str, capsys) -> None:
    bound, measured = BOUNDS[preset]
    plain = nominal(capsys, preset, POLICIES / f"{preset}.safetensors")
    smooth = nominal(capsys, preset, POLICIES / f"{preset}-smooth.safetensors")
    assert plain["completion_rate"] == smooth["completion_rate"] == 1.0
    assert plain["ect"]["mean"] <= bound
    assert plain["ect"]["mean"] == pytest.approx(measured, abs=1e-4)  # the figure in policies/README.md
    assert abs(smooth["ect"]["mean"] - plain["ect"]["mean"]) <= 0.3


# The robust policies (issue 22), as measured when shipped (policies/README.md,
# docs/robust-training.md): nominal ECT, delay 1, failure 0.5's worst agent, and
# environment-worst r 0.1 over every vertex.
ROBUST = {
    "paper-4-targets": {"nominal": 14.6225, "delay": 15.7054, "failure_worst": 15.5600, "env_worst": 17.4910},
    "paper-5-targets": {"nominal": 12.6360, "delay": 13.6735, "failure_worst": 20.2745, "env_worst": 18.5096},
}
# Issue 22's required figures each one meets, of those checked here (and r 0.2's mean, 1.09x
# and 1.34x, not checked here): both all four. paper-5-targets' nominal one by 0.0016.
MEETS = {
    "paper-4-targets": {"nominal", "environment-worst", "failure", "delay"},
    "paper-5-targets": {"nominal", "environment-worst", "failure", "delay"},
}
# What each was fine-tuned from (policies/README.md): both in two stages.
INIT_FROM = {
    "paper-4-targets": "policies/paper-4-targets-robust-stage1.safetensors",
    "paper-5-targets": "policies/paper-5-targets-robust-v2-stage1.safetensors",
}
# Every earlier stage and what it was fine-tuned from; paper-5-targets' earlier line
# (stage1 -> stage2 -> stage3) is kept for the record.
STAGES = {
    "policies/paper-4-targets-robust-stage1.safetensors": "policies/paper-4-targets-smooth.safetensors",
    "policies/paper-5-targets-robust-v2-stage1.safetensors": "policies/paper-5-targets-smooth.safetensors",
    "policies/paper-5-targets-robust-stage1.safetensors": "policies/paper-5-targets-smooth.safetensors",
    "policies/paper-5-targets-robust-stage2.safetensors": "policies/paper-5-targets-robust-stage1.safetensors",
    "policies/paper-5-targets-robust-stage3.safetensors": "policies/paper-5-targets-robust-stage2.safetensors",
}


def evaluated(capsys: pytest.CaptureFixture[str], preset: str, path: Path, attack: str, epsilon: str) -> dict:
    argv = ["evaluate", "--scenario", f"preset:{preset}", "--policy", str(path), "--episodes", "1"]
    assert main([*argv, "--attack", attack, "--epsilon", epsilon]) == 0
    return json.loads(capsys.readouterr().out)["conditions"][1]


@pytest.mark.parametrize("preset", list(ROBUST))
def test_shipped_robust_policies_keep_their_figures(preset: str, capsys) -> None:
    pinned, (_, plain) = ROBUST[preset], BOUNDS[preset]
    path = POLICIES / f"{preset}-robust.safetensors"
    nom = nominal(capsys, preset, path)
    assert nom["completion_rate"] == 1.0
    ect, meets = nom["ect"]["mean"], MEETS[preset]
    assert ect == pytest.approx(pinned["nominal"], abs=1e-4)
    assert (ect <= 1.05 * plain) == ("nominal" in meets)  # issue 22: nominal within 5 % of plain
    delay = evaluated(capsys, preset, path, "delay", "1")
    assert delay["ect"]["mean"] == pytest.approx(pinned["delay"], abs=1e-4)
    assert (delay["ect"]["mean"] <= 1.15 * ect) == ("delay" in meets)
    failure = evaluated(capsys, preset, path, "failure", "0.5")
    assert failure["completion_rate"] == 1.0
    assert failure["worst_case"]["ect"] == pytest.approx(pinned["failure_worst"], abs=1e-4)
    assert (failure["worst_case"]["ect"] <= 2.5 * ect) == ("failure" in meets)
    worst = evaluated(capsys, preset, path, "environment-worst", "0.1")["worst_case"]["ect"]
    assert worst == pytest.approx(pinned["env_worst"], abs=1e-4)
    assert (worst <= 1.5 * ect) == ("environment-worst" in meets)
    # Trained without seeing the world: its metadata records the fine-tuning and the mixture.
    from harvest_core.policies.bundle import load_bundle

    training = json.loads(load_bundle(path).metadata["harvest.training"])
    assert training["config"]["init_from"] == INIT_FROM[preset]
    assert "failure:0.5" in training["config"]["disrupt"]["components"]
    source = load_bundle(POLICIES.parent / INIT_FROM[preset])
    assert training["init_from_sha256"] == source.sha256  # the file it names is the one it started from


@pytest.mark.parametrize("stage", list(STAGES))
def test_each_earlier_stage_is_the_fine_tune_its_recipe_names(stage: str) -> None:
    from harvest_core.policies.bundle import load_bundle

    training = json.loads(load_bundle(POLICIES.parent / stage).metadata["harvest.training"])
    assert training["config"]["init_from"] == STAGES[stage]
    assert training["init_from_sha256"] == load_bundle(POLICIES.parent / STAGES[stage]).sha256


# The DDQN baselines as lattice bundles (issue 23), as measured when shipped (policies/README.md,
# docs/policies.md): the nominal ECT of `harvest evaluate --episodes 1`.
DDQN = {"paper-4-targets": 21.4868, "paper-5-targets": 27.4340}


@pytest.mark.parametrize("preset", list(DDQN))
def test_shipped_ddqn_bundles_complete_and_were_trained_by_the_documented_command(preset: str, capsys) -> None:
    from dataclasses import asdict

    from harvest_core.planning.ddqn import MANIFEST_KEY, DDQNConfig
    from harvest_core.policies.bundle import load_bundle

    path = POLICIES / f"ddqn-{preset}.safetensors"
    nom = nominal(capsys, preset, path)
    assert nom["completion_rate"] == 1.0
    assert nom["ect"]["mean"] == pytest.approx(DDQN[preset], abs=1e-4)
    # `harvest baseline ddqn --scenario preset:P --seed 0 --save FILE` trains with the defaults:
    # the file's configuration is today's DDQNConfig(), so the command rebuilds it.
    bundle = load_bundle(path)
    assert bundle.manifest.action_head == "lattice"
    assert json.loads(bundle.metadata[MANIFEST_KEY])["config"] == json.loads(json.dumps(asdict(DDQNConfig())))
