"""Shared fixtures of the attack tests."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

# The project is not installed in the venv; make the repository root importable so that
# `.venv/bin/pytest tests/attacks` works from a plain checkout.
ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from harvest_core.scenario import Scenario, load_scenario  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    # Tiny tensors on 2 shared cores: intra-op threads only add contention (10x slower).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def paper4() -> Scenario:
    return load_scenario("preset:paper-4-targets")
