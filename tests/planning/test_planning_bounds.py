"""SPEC v2 §4 lower bound: its value on the presets, scenarios where it is attained exactly by
a plan (so a looser or a wrong bound fails), and random plans that never beat it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harvest_core.planning.bounds import lower_bound, lower_bound_terms
from harvest_core.sim.scenario import PRESETS
from harvest_core.sim.simulate import simulate

HOVER = (0.0, 0.0)
TARGET = {"position": [0.0, 0.0], "bandwidth": 1.0, "k": 3.0}  # with h = 1: best rate log2(4) = 2


def test_presets_are_bound_by_the_longest_flight_home() -> None:
    four = lower_bound_terms(PRESETS["paper-4-targets"])
    assert four.value == pytest.approx(math.hypot(7, 8))
    # Target 1 (5 units at bandwidth 0.5), three agents right above it: 5 / (3 * 0.5 * log2(3.8)).
    assert four.data == pytest.approx(5 / (3 * 0.5 * math.log2(1 + 0.7 / 0.25)))
    assert lower_bound(PRESETS["paper-5-targets"]) == pytest.approx(math.hypot(9, 6))


@pytest.mark.parametrize("termination", ["data", "arrival"])
def test_tight_on_data_for_agents_hovering_over_the_target(make_scenario, termination) -> None:
    # Two agents above the target harvest 2 + 2 per step: 12 units take exactly 3 steps.
    home = {"start": [0.0, 0.0], "final": [0.0, 0.0]}
    scenario = make_scenario(targets=[{**TARGET, "data": 12.0}], agents=[home, home], termination=termination)
    assert lower_bound(scenario) == pytest.approx(3.0)
    assert simulate(scenario, [[HOVER, HOVER]] * 3)["ect"] == pytest.approx(lower_bound(scenario), abs=1e-9)


def test_tight_on_data_through_the_hover_time_at_max_steps(make_scenario) -> None:
    # 5 units at rate 2 with max_steps 2: N = 2, then 0.5 of hovering: ECT 2.5 = 5 / 2.
    scenario = make_scenario(targets=[{**TARGET, "data": 5.0}], max_steps=2)
    assert simulate(scenario, [])["ect"] == pytest.approx(2.5, abs=1e-9)
    assert lower_bound(scenario) == pytest.approx(2.5)


@pytest.mark.parametrize(("termination", "rho_max"), [("data", 1.0), ("data", 2.0), ("arrival", 1.0)])
def test_tight_on_travel_for_a_straight_flight_home(make_scenario, termination, rho_max) -> None:
    # No data: only the flight (0, 0) -> (3, 4) of length 5 counts.
    scenario = make_scenario(
        targets=[{**TARGET, "data": 0.0}],
        agents=[{"start": [0.0, 0.0], "final": [3.0, 4.0]}],
        termination=termination,
        rho_max=rho_max,
    )
    straight = [[(rho_max, math.atan2(4.0, 3.0))]] * 5
    assert lower_bound(scenario) == pytest.approx(5.0 / rho_max)
    assert simulate(scenario, straight)["ect"] == pytest.approx(5.0 / rho_max, abs=1e-9)


def test_the_slowest_agent_binds(make_scenario) -> None:
    scenario = make_scenario(
        agents=[{"start": [0.0, 0.0], "final": [1.0, 0.0]}, {"start": [0.0, 0.0], "final": [0.0, 7.0]}]
    )
    assert lower_bound_terms(scenario).travel == pytest.approx(7.0)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_no_random_plan_beats_the_bound(name) -> None:
    scenario = PRESETS[name].model_copy(update={"max_steps": 30})
    rng = np.random.default_rng(0)
    bound = lower_bound(scenario)
    for _ in range(5):
        m = scenario.n_agents
        actions = np.stack([rng.uniform(0, 1, (30, m)), rng.uniform(-math.pi, math.pi, (30, m))], axis=-1).tolist()
        assert simulate(scenario, actions)["ect"] >= bound
