"""The paper authors' recorded PPO trajectories (shared/data/replay), replayed through the
simulator with their channel constant k = 2/3 (see the folder's README)."""

from __future__ import annotations

import json
import math

import pytest

from harvest_core.evaluation.reference import ReferenceEpisode
from harvest_core.sim.scenario import PRESETS, Scenario
from harvest_core.sim.simulate import simulate

CASES = {
    # preset: (file, recorded steps, ECT pinned here)
    "paper-4-targets": ("paper-4-targets-ppo-positions.txt", 16, 16.010799088576153),
    "paper-5-targets": ("paper-5-targets-ppo-positions.txt", 14, 14.017716559643366),
}


def read_positions(path) -> list[list[tuple[float, float]]]:
    rows = []
    for n, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        index, rest = line.split(" ", 1)
        assert int(index) == n
        rows.append([tuple(p) for p in json.loads("[" + rest.replace("] [", "], [") + "]")])
    return rows


def authors_scenario(name: str, **fields: object) -> Scenario:
    data = {**PRESETS[name].model_dump(), **fields}
    for target in data["targets"]:
        target["k"] = 2 / 3
    return Scenario.model_validate(data)


def polar_actions(scenario: Scenario, rows):
    prev = [tuple(a.start) for a in scenario.agents]
    actions = []
    for row in rows:
        actions.append(
            [
                (math.hypot(q[0] - p[0], q[1] - p[1]), math.atan2(q[1] - p[1], q[0] - p[0]))
                for p, q in zip(prev, row, strict=True)
            ]
        )
        prev = row
    return actions


def clipped_path(scenario: Scenario, actions):
    """Positions after each step with rho clipped to rho_max (the bounds never bind here)."""
    pos = [tuple(map(float, a.start)) for a in scenario.agents]
    for step in actions:
        pos = [
            (x + min(rho, scenario.rho_max) * math.cos(al), y + min(rho, scenario.rho_max) * math.sin(al))
            for (x, y), (rho, al) in zip(pos, step, strict=True)
        ]
        assert all(0 <= c <= 10 for p in pos for c in p)
    return pos


@pytest.mark.parametrize("termination", ["data", "arrival"])
@pytest.mark.parametrize("name", list(CASES))
def test_replay_completes_at_the_recorded_step_with_pinned_ect(name: str, termination: str, replay_dir) -> None:
    # The recordings end when the last data is in, with every agent within 0.01 of home: both
    # rules end them at the recorded step, with the same ECT.
    file, recorded_steps, pinned_ect = CASES[name]
    rows = read_positions(replay_dir / file)
    assert len(rows) == recorded_steps
    scenario = authors_scenario(name, termination=termination)
    actions = polar_actions(scenario, rows)
    out = simulate(scenario, actions)

    assert out["steps"] == recorded_steps
    assert out["completed"] is True
    assert out["target_estimated"] == [False] * scenario.n_targets
    assert all(0 < t <= recorded_steps for t in out["target_completion_times"])
    assert out["hover_time"] == 0.0

    # Independent of the channel: completed at N, so ECT = N + the largest distance left after
    # the clipped moves (rho_max = 1).
    finals = [a.final for a in scenario.agents]
    end = clipped_path(scenario, actions)
    for got, want in zip(out["positions"][-1], end, strict=True):
        assert got == [pytest.approx(want[0], abs=1e-12), pytest.approx(want[1], abs=1e-12)]
    by_hand = recorded_steps + max(math.dist(p, f) for p, f in zip(end, finals, strict=True))
    assert out["ect"] == pytest.approx(by_hand, abs=1e-12)
    assert out["ect"] == pytest.approx(pinned_ect, abs=1e-6)
    # The authors' 16.02 / 14.02 add the *sum* of remaining distances after a Riemann-sum
    # channel; SPEC's exact integral and *largest* distance give a little less.
    assert abs(out["ect"] - (recorded_steps + 0.02)) < 0.01


@pytest.mark.parametrize("name", list(CASES))
def test_a_tolerance_tighter_than_the_last_gap_only_changes_arrival(name: str, replay_dir) -> None:
    # arrive_tol 0.001, below the last ~0.01 left to fly: "data" still ends at the recorded
    # step and accounts the gap as travel; "arrival" hovers on (rho = 0 past the recording)
    # to max_steps, and its ECT measures the tolerance, not the flight (SPEC §4).
    file, recorded_steps, pinned_ect = CASES[name]
    actions = polar_actions(authors_scenario(name), read_positions(replay_dir / file))
    data = simulate(authors_scenario(name, arrive_tol=0.001), actions)
    assert (data["steps"], data["completed"]) == (recorded_steps, True)
    assert data["ect"] == pytest.approx(pinned_ect, abs=1e-6)
    arrival = simulate(authors_scenario(name, arrive_tol=0.001, termination="arrival"), actions)
    assert (arrival["steps"], arrival["completed"]) == (100, False)
    assert arrival["ect"] == pytest.approx(100 + data["travel_time"], abs=1e-9)


def test_four_target_replay_clips_two_moves_and_ends_further_than_the_file(replay_dir) -> None:
    """README: moves of length 1.0002 and 1.0008 are clipped to rho_max = 1, which leaves one
    agent ~0.001 further from its destination than the recorded last position."""
    scenario = authors_scenario("paper-4-targets")
    rows = read_positions(replay_dir / CASES["paper-4-targets"][0])
    actions = polar_actions(scenario, rows)
    long_moves = sorted(round(rho, 4) for step in actions for rho, _ in step if rho > 1)
    assert long_moves == [1.0002, 1.0008]
    final = (7.0, 9.0)
    recorded = max(math.dist(p, final) for p in rows[-1])
    simulated = max(math.dist(p, final) for p in simulate(scenario, actions)["positions"][-1])
    assert recorded == pytest.approx(0.01, abs=1e-9)
    assert simulated - recorded == pytest.approx(0.0008, abs=0.0003)


@pytest.mark.parametrize("name", list(CASES))
def test_replay_agrees_with_the_reference_episode(name: str, replay_dir) -> None:
    scenario = authors_scenario(name)
    actions = polar_actions(scenario, read_positions(replay_dir / CASES[name][0]))
    out = simulate(scenario, actions)
    ref = ReferenceEpisode(scenario)
    for step in actions:
        ref.step(step)
    want = ref.outcome()
    assert out["steps"] == want["steps"]
    assert out["ect"] == pytest.approx(want["ect"], abs=1e-9)
    assert out["target_completion_times"] == pytest.approx(want["target_time"], abs=1e-9)
