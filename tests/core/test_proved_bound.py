"""The proved lower bound (`harvest bound`, SPEC v3 §4): its per-move harvest bound against the
exact integral of moves drawn inside the cells, cases where the optimum is known and the bound
attains it, random small scenarios where no plan (planner, A*, random) beats it, certificates
that re-verify (and tampered ones that do not), and planted breaks that the checks catch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harvest_core.evaluation.reference import move_integral
from harvest_core.planning.astar import astar
from harvest_core.planning.optimize import PlannerSettings, plan
from harvest_core.sim.scenario import parse_scenario
from harvest_core.sim.simulate import simulate
from harvest_core.verify import bound_kernels
from harvest_core.verify.bound_certificate import CertificateError, verify_certificate
from harvest_core.verify.lower_bound import proved_lower_bound

COARSE = (0.25, 0.14)  # cell sides in rho_max: enough on these small fields, and quick
HOVER = (0.0, 0.0)


def scenario_of(targets, agents, *, bounds=((0, 4), (0, 4)), max_steps=20, height=0.5):
    return parse_scenario(
        {
            "name": "small",
            "targets": [{"bandwidth": 1.0, "k": 0.7, **t} for t in targets],
            "agents": agents,
            "height": height,
            "rho_max": 1.0,
            "max_steps": max_steps,
            "arrive_tol": 0.05,
            "bounds": [list(b) for b in bounds] if bounds is not None else None,
        }
    )


def straight_flight_scenario():
    """One agent flying (0.5, 1) -> (3.5, 1) at full speed over a target at (2, 1), whose data is
    exactly what that flight collects (measured by the simulator on a target too big to finish)."""
    agents = [{"start": [0.5, 1.0], "final": [3.5, 1.0]}]
    flight = [[(1.0, 0.0)]] * 3
    probe = scenario_of([{"position": [2, 1], "data": 1e9}], agents)
    data = simulate(probe, flight)["collected"][3][0]  # after the three moves
    return scenario_of([{"position": [2, 1], "data": data}], agents), flight


def test_move_bound_holds_for_moves_anywhere_in_the_two_cells() -> None:
    rng = np.random.default_rng(3)
    delta, h = 0.2, 0.5
    for _ in range(400):
        a = rng.uniform(0, 3, 2)
        b = a + rng.uniform(-1, 1, 2)
        s = rng.uniform(0, 3, 2)
        bw, k = rng.uniform(0.5, 2.5), rng.uniform(0.3, 3.0)
        bound = bw / math.log(2) * bound_kernels.move_bound(*a, *b, delta / math.sqrt(2), *s, h * h, k)
        for _ in range(5):
            p = a + rng.uniform(-delta / 2, delta / 2, 2)
            q = b + rng.uniform(-delta / 2, delta / 2, 2)
            exact = move_integral(tuple(p), tuple(q), tuple(s), bw, k, h)
            assert exact <= bound * (1 + 1e-12), (a, b, s, p, q)


def test_move_bound_without_the_cell_inflation_is_caught() -> None:
    """Planted break: credit a move with the harvest of the centre path only (eps = 0). The
    check of the test above must fail on it."""
    rng = np.random.default_rng(3)
    delta, h, violated = 0.2, 0.5, False
    for _ in range(200):
        a, s = rng.uniform(0, 3, 2), rng.uniform(0, 3, 2)
        b = a + rng.uniform(-1, 1, 2)
        bound = 1 / math.log(2) * bound_kernels.move_bound(*a, *b, 0.0, *s, h * h, 0.7)
        p = a + rng.uniform(-delta / 2, delta / 2, 2)
        q = b + rng.uniform(-delta / 2, delta / 2, 2)
        violated |= move_integral(tuple(p), tuple(q), tuple(s), 1.0, 0.7, h) > bound * (1 + 1e-12)
    assert violated


def test_hovering_over_a_target_three_whole_steps_is_proved_optimal() -> None:
    # Data 2.5 steps' worth at the best rate: the simple bound says 2.5, but an episode's steps
    # are whole and two steps harvest at most 2 x the best rate, so ECT >= 3; hovering 3 steps
    # attains it. The bound must be 3 exactly (the search tries integers first).
    best = math.log2(1 + 0.7 / 0.25)
    sc = scenario_of([{"position": [2, 2], "data": 2.5 * best}], [{"start": [2, 2], "final": [2, 2]}])
    found = proved_lower_bound(sc, time_limit=30, resolutions=COARSE)
    achieved = simulate(sc, [[HOVER]] * 3)["ect"]
    assert found.simple_lower_bound == pytest.approx(2.5)
    assert found.lower_bound == 3.0 == achieved
    assert verify_certificate(sc, found.certificate) == 3.0


def test_straight_flight_over_a_target_is_proved_optimal() -> None:
    # No episode is shorter than the flight (3.0), and the bound proves 3.0.
    sc, flight = straight_flight_scenario()
    achieved = simulate(sc, flight)
    assert achieved["completed"] and achieved["ect"] == pytest.approx(3.0, abs=1e-12)
    found = proved_lower_bound(sc, time_limit=30, resolutions=COARSE)
    assert 3.0 - 1e-9 <= found.lower_bound <= achieved["ect"]


def random_scenarios(count: int):
    rng = np.random.default_rng(11)
    for _ in range(count):
        n_agents, n_targets = int(rng.integers(1, 3)), int(rng.integers(1, 3))
        targets = [
            {"position": rng.uniform(0.5, 3.5, 2).round(2).tolist(), "data": round(float(rng.uniform(1, 4)), 2),
             "bandwidth": round(float(rng.uniform(0.5, 2)), 2)}
            for _ in range(n_targets)
        ]  # fmt: skip
        agents = [
            {"start": rng.uniform(0, 4, 2).round(2).tolist(), "final": rng.uniform(0, 4, 2).round(2).tolist()}
            for _ in range(n_agents)
        ]
        yield scenario_of(targets, agents)


def achieved_ects(sc, rng: np.random.Generator) -> dict[str, float]:
    """ECTs that plans reach in the simulator: the planner, A*, and random plans."""
    found = plan(sc, seed=0, time_limit=20, settings=PlannerSettings(restarts=8, iterations=60, polish_copies=2))
    out = {"planner": simulate(sc, found.actions)["ect"]}
    out["astar"] = simulate(sc, astar(sc, time_limit=1.5, improved=True).actions)["ect"]
    for r in range(8):
        actions = [[(float(rng.uniform(0, 1)), float(rng.uniform(-math.pi, math.pi))) for _ in sc.agents]
                   for _ in range(sc.max_steps)]  # fmt: skip
        out[f"random {r}"] = simulate(sc, actions)["ect"]
    return out


def test_no_plan_beats_the_bound_on_random_small_scenarios() -> None:
    rng = np.random.default_rng(5)
    for sc in random_scenarios(3):
        found = proved_lower_bound(sc, time_limit=30, resolutions=COARSE)
        assert found.lower_bound >= found.simple_lower_bound
        if found.certificate is not None:
            assert verify_certificate(sc, found.certificate) == found.lower_bound
        for source, ect in achieved_ects(sc, rng).items():
            assert found.lower_bound <= ect, (source, ect, found.lower_bound, sc.model_dump())


def test_a_relaxation_of_slower_agents_is_caught() -> None:
    """Planted break: prove the bound for agents slower than the scenario's (rho_max x 0.9).
    The straight flight of the true scenario then beats the printed bound: the comparison the
    soundness test makes catches it."""
    sc, flight = straight_flight_scenario()
    wrong = sc.model_copy(update={"rho_max": 0.9})
    assert proved_lower_bound(wrong, time_limit=30, resolutions=COARSE).lower_bound > simulate(sc, flight)["ect"]


def test_a_relaxation_of_lower_rates_is_caught() -> None:
    """Planted break: prove the bound for rates 1 % below the channel's. Hovering over the
    target, where the relaxation is exact (the best rate), 3 steps collect the data in the true
    scenario but not in the wrong one, whose bound (4) the hover plan then beats."""
    best = math.log2(1 + 0.7 / 0.25)
    sc = scenario_of([{"position": [2, 2], "data": 3 * best * (1 - 1e-7)}], [{"start": [2, 2], "final": [2, 2]}])
    achieved = simulate(sc, [[HOVER]] * 3)["ect"]
    assert proved_lower_bound(sc, time_limit=30, resolutions=COARSE).lower_bound == 3.0 == achieved
    wrong = sc.model_copy(update={"targets": [sc.targets[0].model_copy(update={"bandwidth": 0.99})]})
    assert proved_lower_bound(wrong, time_limit=30, resolutions=COARSE).lower_bound > achieved


def test_a_tampered_certificate_is_refused() -> None:
    best = math.log2(1 + 0.7 / 0.25)
    sc = scenario_of([{"position": [2, 2], "data": 2.5 * best}], [{"start": [2, 2], "final": [2, 2]}])
    cert = proved_lower_bound(sc, time_limit=30, resolutions=COARSE).certificate
    for change in ({"horizon": 4.0, "steps": 3}, {"grid": {**cert["grid"], "shape": [4, 4]}}, {"multipliers": [-1.0]}):
        with pytest.raises(CertificateError):
            verify_certificate(sc, {**cert, **change})
    # Against less data the same multipliers prove nothing.
    easier = sc.model_copy(update={"targets": [sc.targets[0].model_copy(update={"data": 1.5 * best})]})
    with pytest.raises(CertificateError):
        verify_certificate(easier, cert)


def test_same_scenario_same_bound_and_certificate() -> None:
    """The service caches the bound per scenario as a pure function of it: two runs agree."""
    sc, _ = straight_flight_scenario()
    sc = sc.model_copy(update={"targets": [sc.targets[0].model_copy(update={"data": 2 * sc.targets[0].data})]})
    runs = [proved_lower_bound(sc, time_limit=30, resolutions=COARSE).as_dict() for _ in range(2)]
    for run in runs:
        del run["cpu_s"]
    assert runs[0] == runs[1] and runs[0]["lower_bound"] > runs[0]["simple_lower_bound"]
