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
