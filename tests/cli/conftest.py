"""Scenario files shared by the CLI tests."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harvest_core.sim.scenario import PRESETS


@pytest.fixture
def short_paper4(tmp_path) -> Path:
    """paper-4-targets with max_steps 12 (fast), as a scenario file."""
    path = tmp_path / "short4.json"
    path.write_text(
        json.dumps({**PRESETS["paper-4-targets"].model_dump(mode="json"), "name": "short4", "max_steps": 12})
    )
    return path


@pytest.fixture
def tiny_file(tmp_path) -> Path:
    """One target at the origin (data 5, rate 2 when hovering over it), one agent 1 west of
    it whose destination is the target."""
    path = tmp_path / "tiny.json"
    path.write_text(
        json.dumps(
            {
                "targets": [{"position": [0, 0], "data": 5, "bandwidth": 1, "k": 3}],
                "agents": [{"start": [-1, 0], "final": [0, 0]}],
                "height": 1,
                "rho_max": 1,
                "max_steps": 30,
                "arrive_tol": 0.05,
            }
        )
    )
    return path
