"""The planner: beats the straight flight home, prints only what the simulator gives, is
deterministic for a seed, and honours the arrival rule."""

from __future__ import annotations

import math

import pytest

from harvest_core.planning.bounds import lower_bound
from harvest_core.planning.optimize import PlannerSettings, home_actions, plan
from harvest_core.sim.scenario import parse_scenario
from harvest_core.sim.simulate import simulate

# One agent flies (0, 0) -> (4, 0); the target at (2, 2) is too far from that line to finish
# its data on the way, so the straight plan ends hovering at home for a long while.
DETOUR = {
    "name": "detour",
    "targets": [{"position": [2.0, 2.0], "data": 3.0, "bandwidth": 1.0, "k": 1.0}],
    "agents": [{"start": [0.0, 0.0], "final": [4.0, 0.0]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 30,
    "arrive_tol": 0.05,
    "bounds": [[0.0, 5.0], [0.0, 5.0]],
}
SMALL = PlannerSettings(restarts=6, iterations=40, horizons=(5,))


@pytest.mark.parametrize("termination", ["data", "arrival"])
def test_planner_beats_the_straight_line_and_replays_exactly(termination) -> None:
    scenario = parse_scenario({**DETOUR, "termination": termination})
    straight = simulate(scenario, home_actions(scenario, [[0.0, 0.0]]))["ect"]
    found = plan(scenario, seed=0, time_limit=60, settings=SMALL)
    replay = simulate(scenario, found.actions)
    assert replay["completed"]
    assert replay["ect"] == found.ect  # the number printed is the simulator's, bit for bit
    assert found.steps == replay["steps"] == len(found.actions)
    assert found.ect < straight - 1.0
    assert found.ect >= lower_bound(scenario)
    if termination == "arrival":
        assert replay["travel_time"] <= scenario.arrive_tol


def test_planner_is_deterministic_for_a_seed() -> None:
    scenario = parse_scenario(DETOUR)
    first = plan(scenario, seed=3, time_limit=60, settings=SMALL)
    second = plan(scenario, seed=3, time_limit=60, settings=SMALL)
    assert first.actions == second.actions and first.ect == second.ect
    assert not first.stopped_by_time_limit


def test_home_actions_land_exactly_home() -> None:
    scenario = parse_scenario({**DETOUR, "termination": "arrival", "targets": [{**DETOUR["targets"][0], "data": 0.0}]})
    result = simulate(scenario, home_actions(scenario, [[0.0, 0.0]]))
    assert result["steps"] == 4 and result["ect"] == pytest.approx(4.0, abs=1e-12)
    assert math.isclose(result["positions"][-1][0][0], 4.0, abs_tol=1e-12)


def test_a_horizon_too_short_to_finish_still_reports_the_exact_ect() -> None:
    # max_steps 2: the data cannot be finished, the ECT then counts the hover time (SPEC §4).
    scenario = parse_scenario({**DETOUR, "max_steps": 2})
    found = plan(scenario, seed=0, time_limit=60, settings=PlannerSettings(restarts=4, iterations=20))
    replay = simulate(scenario, found.actions)
    assert not replay["completed"] and math.isfinite(found.ect)
    assert replay["ect"] == found.ect


def test_snap_home_aims_reachable_last_moves_exactly_and_keeps_the_others() -> None:
    import math

    from harvest_core.planning.optimize import snap_home
    from harvest_core.sim.scenario import parse_scenario
    from harvest_core.sim.simulate import simulate

    scenario = parse_scenario(
        {
            "targets": [{"position": [5.0, 5.0], "data": 0.0, "bandwidth": 1.0, "k": 1.0}],
            "agents": [{"start": [0.0, 0.0], "final": [0.0, 0.5]}, {"start": [3.0, 0.0], "final": [3.0, 2.5]}],
            "height": 1.0,
            "rho_max": 1.0,
            "max_steps": 5,
            "arrive_tol": 0.05,
        }
    )
    short = [[(0.499, math.pi / 2), (1.0, math.pi / 2)]]  # agent 0 stops 0.001 short; agent 1 cannot arrive
    before = simulate(scenario, short)
    snapped = snap_home(scenario, short, before["positions"])
    assert snapped[0][0] == (0.5, math.atan2(0.5, 0.0)) and snapped[0][1] == short[0][1]
    after = simulate(scenario, snapped)
    assert after["positions"][-1][0] == [pytest.approx(0.0, abs=1e-15), pytest.approx(0.5, abs=1e-15)]
    # Agent 1 (1.5 from home) sets the travel time either way; alone, agent 0's snap saves 0.001.
    assert after["ect"] == pytest.approx(before["ect"]) == pytest.approx(1 + 1.5)
    alone = scenario.model_copy(update={"agents": scenario.agents[:1]})
    first = [[short[0][0]]]
    gained = simulate(alone, snap_home(alone, first, simulate(alone, first)["positions"]))
    assert simulate(alone, first)["ect"] == pytest.approx(1.001) and gained["ect"] == pytest.approx(1.0, abs=1e-12)
