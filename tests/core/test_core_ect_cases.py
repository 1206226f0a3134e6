"""SPEC §3-4 on scenarios small enough to work out by hand, through `simulate`.

Unless a test says otherwise (see the `make_scenario` fixture): one target at the origin,
bandwidth 1, k 3, height 1, so an agent hovering over it harvests log2(1 + 3/1) = 2 per unit
time; an agent at distance d harvests log2(1 + 3 / (d^2 + 1)).
"""

from __future__ import annotations

import math

import pytest
from scipy.integrate import quad

from harvest_core.sim.simulate import parse_actions, simulate

HOVER = [0.0, 0.0]


def r(d_sq: float, b: float = 1.0, k: float = 3.0, h: float = 1.0) -> float:
    """Rate at squared ground distance d_sq from a target."""
    return b * math.log2(1.0 + k / (d_sq + h * h))


def agents(*pairs):
    return [{"start": list(s), "final": list(f)} for s, f in pairs]


def test_completed_ect_is_steps_plus_travel_residual(make_scenario) -> None:
    # data 3 at rate 2: 2 after step 1, done half-way through step 2 (tau = 1.5); the agent
    # is 0.05 from its destination (within arrive_tol 0.1), so the episode ends after step 2.
    sc = make_scenario(
        targets=[{"position": [0, 0], "data": 3, "bandwidth": 1, "k": 3}],
        agents=agents(((0, 0), (0.03, 0.04))),
        arrive_tol=0.1,
        rho_max=0.5,
    )
    out = simulate(sc, [])
    assert out["steps"] == 2
    assert out["completed"] is True
    assert out["hover_time"] == 0.0
    assert out["travel_time"] == pytest.approx(0.05 / 0.5, rel=1e-12)
    assert out["ect"] == pytest.approx(2 + 0.1, rel=1e-12)
    assert out["target_completion_times"] == [pytest.approx(1.5, abs=1e-9)]
    assert out["target_estimated"] == [False]
    assert out["collected"] == [[0.0], [pytest.approx(2.0, rel=1e-14)], [3.0]]


def test_data_left_hover_time_is_remaining_over_sum_of_rates_at_final_positions(make_scenario) -> None:
    # Two agents hover, at distance 0 and 1 from the target: rates 2 and log2(2.5) add.
    sc = make_scenario(
        targets=[{"position": [0, 0], "data": 10, "bandwidth": 1, "k": 3}],
        agents=agents(((0, 0), (0, 0)), ((1, 0), (1, 0))),
        max_steps=2,
    )
    total = r(0) + r(1)
    out = simulate(sc, [])
    assert out["steps"] == 2
    assert out["completed"] is False
    assert out["collected"][-1][0] == pytest.approx(2 * total, rel=1e-13)
    hover = (10 - 2 * total) / total
    assert out["hover_time"] == pytest.approx(hover, rel=1e-12)
    assert out["travel_time"] == 0.0
    assert out["ect"] == pytest.approx(2 + hover, rel=1e-12)
    assert out["target_completion_times"] == [pytest.approx(2 + hover, rel=1e-12)]
    assert out["target_estimated"] == [True]


def test_away_from_destination_travel_is_max_distance_over_rho_max(make_scenario) -> None:
    # "arrival": nothing to harvest (complete at time 0); agent 1 moves 2 east and then
    # hovers, agent 2 stays; after max_steps = 3 they are sqrt(17) and 1 from their
    # destinations, never within arrive_tol, so the episode runs to max_steps.
    sc = make_scenario(
        targets=[{"position": [5, 5], "data": 0, "bandwidth": 1, "k": 3}],
        agents=agents(((0, 0), (3, 4)), ((0, 0), (0, 1))),
        rho_max=2.0,
        max_steps=3,
        termination="arrival",
    )
    out = simulate(sc, [[[2.0, 0.0], HOVER]])
    assert out["steps"] == 3
    assert out["completed"] is False
    assert out["positions"][-1] == [[pytest.approx(2.0, abs=1e-15), pytest.approx(0.0, abs=1e-15)], [0.0, 0.0]]
    assert out["hover_time"] == 0.0
    assert out["travel_time"] == pytest.approx(math.sqrt(17) / 2, rel=1e-14)
    assert out["ect"] == pytest.approx(3 + math.sqrt(17) / 2, rel=1e-14)
    assert out["target_completion_times"] == [0.0]
    assert out["target_estimated"] == [False]


def test_data_rule_ends_after_the_first_step_when_all_data_is_in(make_scenario) -> None:
    # The same moves under "data" (the default): every target is complete, so the episode is
    # done after step 1 (SPEC §4: done is judged after a step), wherever the agents are; the
    # flight home is the travel time, sqrt(1 + 16) / 2 for the slower agent.
    sc = make_scenario(
        targets=[{"position": [5, 5], "data": 0, "bandwidth": 1, "k": 3}],
        agents=agents(((0, 0), (3, 4)), ((0, 0), (0, 1))),
        rho_max=2.0,
        max_steps=3,
    )
    out = simulate(sc, [[[2.0, 0.0], HOVER]])
    assert out["steps"] == 1
    assert out["completed"] is True
    assert out["travel_time"] == pytest.approx(math.sqrt(17) / 2, rel=1e-14)
    assert out["ect"] == pytest.approx(1 + math.sqrt(17) / 2, rel=1e-14)


def test_data_rule_ends_at_the_last_data_far_from_home(make_scenario) -> None:
    # Hovering over the target at the origin (rate 2), data 3: complete during step 2
    # (tau = 1.5). The destination is 4 away, far beyond arrive_tol: "data" ends the episode
    # after step 2 and adds the flight home at rho_max 2 (ECT 2 + 4/2 = 4); "arrival" makes the
    # policy (here: hovering) fly home itself, so it runs to max_steps = 6 (ECT 6 + 2 = 8).
    fields = {
        "targets": [{"position": [0, 0], "data": 3, "bandwidth": 1, "k": 3}],
        "agents": agents(((0, 0), (0, 4))),
        "rho_max": 2.0,
        "max_steps": 6,
    }
    data = simulate(make_scenario(**fields), [])
    assert (data["steps"], data["completed"]) == (2, True)
    assert data["hover_time"] == 0.0
    assert data["travel_time"] == pytest.approx(2.0, rel=1e-15)
    assert data["ect"] == pytest.approx(4.0, rel=1e-15)
    assert data["target_completion_times"] == [pytest.approx(1.5, abs=1e-9)]
    arrival = simulate(make_scenario(**fields, termination="arrival"), [])
    assert (arrival["steps"], arrival["completed"]) == (6, False)
    assert arrival["ect"] == pytest.approx(8.0, rel=1e-15)
    # Flying home after the data (two steps of 2 north): "arrival" is then done too, with the
    # ECT that "data" accounted without the flight: 4 either way.
    home = [[HOVER], [HOVER], [[2.0, math.pi / 2]], [[2.0, math.pi / 2]]]
    flown = simulate(make_scenario(**fields, termination="arrival"), home)
    assert (flown["steps"], flown["completed"]) == (4, True)
    assert flown["ect"] == pytest.approx(data["ect"], abs=1e-12)


def test_data_rule_needs_every_target(make_scenario) -> None:
    # Two targets; the far one is never finished: no rule ends the episode before max_steps.
    sc = make_scenario(
        targets=[
            {"position": [0, 0], "data": 1, "bandwidth": 1, "k": 3},
            {"position": [50, 0], "data": 1, "bandwidth": 1, "k": 3},
        ],
        max_steps=4,
    )
    out = simulate(sc, [])
    assert (out["steps"], out["completed"]) == (4, False)
    assert out["target_estimated"] == [False, True]


def test_data_left_and_away_both_add(make_scenario) -> None:
    # Hovering at the start over the target, 5 from the destination: after 2 steps 4 of 10
    # collected, hover 6 / 2 = 3, travel 5 / 1: ECT = 2 + 3 + 5.
    sc = make_scenario(
        targets=[{"position": [0, 0], "data": 10, "bandwidth": 1, "k": 3}], agents=agents(((0, 0), (3, 4))), max_steps=2
    )
    out = simulate(sc, [])
    assert out["completed"] is False
    assert out["hover_time"] == pytest.approx(3.0, rel=1e-13)
    assert out["travel_time"] == pytest.approx(5.0, rel=1e-15)
    assert out["ect"] == pytest.approx(10.0, rel=1e-13)
    # The target's own estimate does not include the travel.
    assert out["target_completion_times"] == [pytest.approx(5.0, rel=1e-13)]


def test_per_target_times_mix_exact_and_estimated(make_scenario) -> None:
    # Target A (origin, data 3) completes half-way through step 2 at rate 2 -> tau = 1.5.
    # Target B (10 away, data 100) cannot: estimated N + (100 - N r_B) / r_B. A data-0 target C
    # is complete at time 0. The largest estimate is the hover time.
    targets = [
        {"position": [0, 0], "data": 3, "bandwidth": 1, "k": 3},
        {"position": [10, 0], "data": 100, "bandwidth": 1, "k": 3},
        {"position": [2, 2], "data": 0, "bandwidth": 1, "k": 3},
    ]
    sc = make_scenario(targets=targets, max_steps=4)
    out = simulate(sc, [])
    r_b = r(100.0)
    est_b = 4 + (100 - 4 * r_b) / r_b
    assert out["steps"] == 4
    assert out["target_estimated"] == [False, True, False]
    assert out["target_completion_times"][0] == pytest.approx(1.5, abs=1e-9)
    assert out["target_completion_times"][1] == pytest.approx(est_b, rel=1e-12)
    assert out["target_completion_times"][2] == 0.0
    assert out["hover_time"] == pytest.approx(est_b - 4, rel=1e-12)
    assert out["ect"] == pytest.approx(est_b, rel=1e-12)
    # A is snapped to its data exactly when it completes and never goes over.
    assert [row[0] for row in out["collected"]] == [0.0, pytest.approx(2.0, rel=1e-14), 3.0, 3.0, 3.0]


def test_hover_time_is_the_slowest_incomplete_target_not_their_sum(make_scenario) -> None:
    # Two targets left incomplete after 2 steps, each finished by hovering in parallel: the
    # mission waits for the slower one (SPEC §4: max over targets), not for both in turn.
    targets = [
        {"position": [0, 0], "data": 10, "bandwidth": 1, "k": 3},
        {"position": [3, 0], "data": 20, "bandwidth": 1, "k": 3},
    ]
    sc = make_scenario(targets=targets, max_steps=2)
    out = simulate(sc, [])
    rate_a, rate_b = r(0.0), r(9.0)
    left_a, left_b = (10 - 2 * rate_a) / rate_a, (20 - 2 * rate_b) / rate_b
    assert out["target_estimated"] == [True, True]
    assert min(left_a, left_b) > 0.5  # both contribute: a sum would differ by more than rounding
    assert out["hover_time"] == pytest.approx(max(left_a, left_b), rel=1e-12)
    assert out["ect"] == pytest.approx(2 + max(left_a, left_b), rel=1e-12)
    assert out["target_completion_times"] == [
        pytest.approx(2 + left_a, rel=1e-12),
        pytest.approx(2 + left_b, rel=1e-12),
    ]


def test_completion_during_a_move_uses_the_integral(make_scenario) -> None:
    # One agent flies east at speed 1 from (-0.5, 0) over the target at the origin; data is
    # half of what the move harvests, so tau is where the integral reaches it (scipy here).
    sc = make_scenario(
        agents=agents(((-0.5, 0), (0.5, 0))),
        arrive_tol=1e-6,
        max_steps=1,
        targets=[{"position": [0, 0], "data": 1.0, "bandwidth": 1, "k": 3}],
    )

    def harvested(t: float) -> float:
        return quad(lambda u: r((-0.5 + u) ** 2), 0, t, epsabs=0, epsrel=1e-13)[0]

    whole = harvested(1.0)
    assert whole > 1.0
    out = simulate(sc, [[[1.0, 0.0]]])
    from scipy.optimize import brentq

    tau = brentq(lambda t: harvested(t) - 1.0, 0, 1, xtol=1e-14)
    assert out["completed"] is True
    assert out["steps"] == 1
    assert out["collected"][-1] == [1.0]
    assert out["target_completion_times"][0] == pytest.approx(tau, abs=1e-9)
    assert out["ect"] == pytest.approx(1.0 + math.dist(out["positions"][-1][0], (0.5, 0)), abs=1e-12)


def test_zero_data_target_is_complete_at_time_zero_and_episode_needs_one_step(make_scenario) -> None:
    sc = make_scenario(targets=[{"position": [0, 0], "data": 0, "bandwidth": 1, "k": 3}])
    out = simulate(sc, [])
    # SPEC §4: done is checked "after step n", so the first step always runs.
    assert out["steps"] == 1
    assert out["completed"] is True
    assert out["ect"] == 1.0
    assert out["target_completion_times"] == [0.0]
    assert out["target_estimated"] == [False]
    assert out["collected"] == [[0.0], [0.0]]


def test_max_steps_reached(make_scenario) -> None:
    sc = make_scenario(targets=[{"position": [0, 0], "data": 1000, "bandwidth": 1, "k": 3}], max_steps=7)
    out = simulate(sc, [[[0.3, 0.0]]] * 20)
    assert out["steps"] == 7
    assert out["completed"] is False
    assert len(out["positions"]) == 8
    assert len(out["collected"]) == 8
    assert out["positions"][-1][0][0] == pytest.approx(2.1, abs=1e-12)


@pytest.mark.parametrize(
    ("start", "action", "end"),
    [
        ((9.5, 5.0), (1.0, 0.0), (10.0, 5.0)),  # east through x = 10: stops at the bound
        ((0.2, 5.0), (1.0, math.pi), (0.0, 5.0)),  # west through x = 0
        ((5.0, 9.9), (1.0, math.pi / 2), (5.0, 10.0)),  # north through y = 10
        ((5.0, 0.1), (1.0, -math.pi / 2), (5.0, 0.0)),  # south through y = 0
        ((9.5, 9.8), (1.0, math.pi / 4), (10.0, 10.0)),  # into the corner
        # Coordinate-wise clamp (SPEC §3.2): x stops at 10, y keeps its full component.
        ((9.5, 5.0), (1.0, math.pi / 4), (10.0, 5.0 + math.sqrt(0.5))),
        ((10.0, 5.0), (1.0, 0.0), (10.0, 5.0)),  # already on the bound, pushing out: no move
    ],
)
def test_bounds_clamp_the_endpoint(make_scenario, start, action, end) -> None:
    sc = make_scenario(
        agents=agents((start, (5, 5))),
        bounds=[[0, 10], [0, 10]],
        max_steps=1,
        targets=[{"position": [5, 5], "data": 100, "bandwidth": 1, "k": 3}],
    )
    out = simulate(sc, [[list(action)]])
    got = out["positions"][1][0]
    assert got == [pytest.approx(end[0], abs=1e-12), pytest.approx(end[1], abs=1e-12)]
    # The harvest is along the clamped segment start -> end (constant speed over the step).
    want = quad(
        lambda u: r((start[0] + u * (got[0] - start[0]) - 5) ** 2 + (start[1] + u * (got[1] - start[1]) - 5) ** 2),
        0,
        1,
        epsabs=0,
        epsrel=1e-13,
    )[0]
    assert out["collected"][1][0] == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize(
    ("rho", "moved"),
    [(5.0, 1.0), (1.0, 1.0), (0.25, 0.25), (0.0, 0.0), (-1.0, 0.0), (-1e-12, 0.0)],
)
def test_rho_is_clipped_to_zero_and_rho_max(make_scenario, rho, moved) -> None:
    sc = make_scenario(
        agents=agents(((0, 0), (9, 9))),
        max_steps=1,
        targets=[{"position": [0, 0], "data": 100, "bandwidth": 1, "k": 3}],
    )
    alpha = 0.3 + 6 * math.pi  # any real angle
    out = simulate(sc, [[[rho, alpha]]])
    x, y = out["positions"][1][0]
    assert math.hypot(x, y) == pytest.approx(moved, abs=1e-12)
    if moved:
        assert math.atan2(y, x) == pytest.approx(0.3, abs=1e-12)
    else:  # negative rho never flies backwards
        assert (x, y) == (0.0, 0.0)


def test_steps_beyond_the_action_list_hover_and_run_stops_when_done(make_scenario) -> None:
    # Fly 1 east onto a target 1 away, then hover there (no more actions) until data 5 is in.
    sc = make_scenario(
        agents=agents(((0, 0), (1, 0))), targets=[{"position": [1, 0], "data": 5, "bandwidth": 1, "k": 3}]
    )
    out = simulate(sc, [[[1.0, 0.0]]])
    assert out["completed"] is True
    assert all(p == [[1.0, 0.0]] for p in out["positions"][1:])
    first = out["collected"][1][0]
    # then 2 per step: done in step n where first + 2 (n - 1) >= 5
    n = 1 + math.ceil((5 - first) / 2)
    assert out["steps"] == n
    assert out["target_completion_times"][0] == pytest.approx(n - 1 + (5 - first - 2 * (n - 2)) / 2, abs=1e-9)
    # Extra actions after done are never executed.
    longer = simulate(sc, [[[1.0, 0.0]]] + [[HOVER]] * 50)
    assert longer["steps"] == n
    assert longer == out


def test_parse_actions_refuses_malformed_lists() -> None:
    from harvest_core.errors import EvaluationError

    assert parse_actions([[[1, 0]], [[0.5, 2]]], 1) == [[(1.0, 0.0)], [(0.5, 2.0)]]
    for bad in ({"a": 1}, [[[1, 0], [1, 0]]], [[[1]]], [[[1, "x"]]], [[[1, float("nan")]]], [[[True, 0]]], [[1, 0]]):
        with pytest.raises(EvaluationError):
            parse_actions(bad, 1)
