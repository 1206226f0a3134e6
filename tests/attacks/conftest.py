"""Shared fixtures of the attack tests."""

from __future__ import annotations

import pytest

from harvest_core.sim.scenario import Scenario, load_scenario


@pytest.fixture(scope="session")
def paper4() -> Scenario:
    return load_scenario("preset:paper-4-targets")
