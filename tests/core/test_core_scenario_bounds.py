"""Issue 12, defect 1: every number a scenario may carry is either valid for the whole pipeline
(validation -> float32 policy -> simulator -> ECT) or refused at validation, naming the field.

Before the bounds, rho_max 1e308 crashed a float32 policy's clamp ("value cannot be converted
to type float without overflow"), and k or bandwidth at 5e-324, or height or data near 1e308,
failed late with "ECT is not finite"."""

from __future__ import annotations

import json
import math

import pytest

from harvest_core.errors import EvaluationError, ScenarioError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import (
    MAX_DATA,
    MAX_LENGTH,
    MAX_STEPS,
    MIN_LENGTH,
    PRESETS,
    RATE_RANGE,
    parse_scenario,
)
from harvest_core.sim.simulate import simulate

BASE = {
    "targets": [{"position": [1.0, 1.0], "data": 2.0, "bandwidth": 1.0, "k": 1.0}],
    "agents": [{"start": [0.0, 0.0], "final": [2.0, 0.0]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 5,
    "arrive_tol": 0.05,
}


def _with(**changes: object) -> dict:
    data = json.loads(json.dumps(BASE))
    for path, value in changes.items():
        node = data
        *parents, last = [int(p) if p.isdigit() else p for p in path.split("__")]
        for p in parents:
            node = node[p]
        node[last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("rho_max", 1e308, "rho_max"),
        ("rho_max", 3.5e38, "rho_max"),  # just above float32's maximum
        ("rho_max", 5e-324, "rho_max"),
        ("height", 1e308, "height"),
        ("height", 5e-324, "height"),
        ("targets__0__data", 1e308, "targets[0].data"),
        ("targets__0__k", 5e-324, "targets[0].k"),
        ("targets__0__bandwidth", 5e-324, "targets[0].bandwidth"),
        ("targets__0__k", 1e308, "targets[0].k"),
        ("targets__0__position", [1e300, 0.0], "targets[0].position[0]"),
        ("agents__0__final", [0.0, -1e300], "agents[0].final[1]"),
        ("arrive_tol", 1e308, "arrive_tol"),
        ("max_steps", 10**30, "max_steps"),
        ("bounds", [[-1e308, 1e308], [0, 1]], "bounds[0][0]"),
    ],
)
def test_out_of_range_numbers_are_refused_naming_the_field(path: str, value: object, field: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_with(**{path: value}))
    assert f"{field}:" in str(err.value)


def _ect_of(data: dict, *, rho_bias: float) -> float:
    """The nominal mean ECT of a float32 policy (as uploaded files are) on this scenario."""
    scenario = parse_scenario(data)
    net = init_network(scenario, seed=0)
    net.actor[-1].bias.data[0::2] = rho_bias  # > 0: the agents fly off at full speed
    bundle, _ = net.to_bundle()
    report = evaluate(scenario, bundle, attacks=["uniform"], epsilons=[0.5], episodes=2, seed=0)
    return report["conditions"][0]["ect"]["mean"]


LOW_RATE, HIGH_RATE = RATE_RANGE
FAR = [-MAX_LENGTH, MAX_LENGTH]


@pytest.mark.parametrize(
    "changes",
    [
        # The weakest channel at the largest distances, the most data, the slowest agents.
        {
            "targets__0__k": LOW_RATE,
            "targets__0__bandwidth": LOW_RATE,
            "targets__0__data": MAX_DATA,
            "height": MAX_LENGTH,
            "targets__0__position": [MAX_LENGTH, MAX_LENGTH],
            "agents__0__start": [-MAX_LENGTH, -MAX_LENGTH],
            "agents__0__final": [MAX_LENGTH, -MAX_LENGTH],
            "rho_max": MIN_LENGTH,
        },
        # The fastest agents flying away from everything for every step.
        {
            "rho_max": MAX_LENGTH,
            "targets__0__k": LOW_RATE,
            "targets__0__bandwidth": LOW_RATE,
            "targets__0__data": MAX_DATA,
            "agents__0__start": FAR,
            "agents__0__final": [-MAX_LENGTH, -MAX_LENGTH],
        },
        # The strongest channel, the lowest drone, at the largest bounds.
        {
            "targets__0__k": HIGH_RATE,
            "targets__0__bandwidth": HIGH_RATE,
            "height": MIN_LENGTH,
            "arrive_tol": MAX_LENGTH,
            "bounds": [FAR, FAR],
            "rho_max": MAX_LENGTH,
        },
        {"targets__0__data": 0.0, "targets__0__k": LOW_RATE},
        # A corridor: bounds min = max pin y (SPEC §3.2's clamp to [0, 0]).
        {"bounds": [[-5.0, 5.0], [0.0, 0.0]]},
        # Both axes pinned: the agents cannot move; the data is harvested by hovering.
        {"bounds": [[0.0, 0.0], [0.0, 0.0]], "agents__0__final": [0.0, 0.0]},
    ],
    ids=["weakest", "fastest-away", "strongest", "no-data", "corridor", "pinned"],
)
def test_the_corners_of_the_valid_range_evaluate_to_a_finite_ect(changes: dict) -> None:
    for rho_bias in (0.0, 1e3):
        ect = _ect_of(_with(**changes), rho_bias=rho_bias)
        assert math.isfinite(ect) and ect > 0 or ect == 0


def test_max_steps_bound_is_the_one_documented() -> None:
    assert parse_scenario(_with(max_steps=MAX_STEPS)).max_steps == MAX_STEPS


def test_underflowing_rate_is_an_error_not_a_null_ect():
    data = PRESETS["paper-4-targets"].model_dump(mode="json")
    data["targets"][0]["bandwidth"] = 1e-320
    # Refused at validation (every number valid for the whole pipeline)...
    with pytest.raises(ScenarioError, match=r"targets\[0\]\.bandwidth"):
        parse_scenario(data)
    # ...and a scenario built around the validation still fails with a clear error, not a null ECT.
    preset = PRESETS["paper-4-targets"]
    weak = preset.model_copy(
        update={"targets": [preset.targets[0].model_copy(update={"bandwidth": 1e-320}), *preset.targets[1:]]}
    )
    with pytest.raises(EvaluationError, match="not finite"):
        simulate(weak, [])


def test_a_zero_width_axis_pins_that_coordinate() -> None:
    """Issue 28: bounds with min = max were refused although SPEC §1 allows them; the clamp of
    SPEC §3.2 gives them a meaning (the agents fly on a line), and a fresh policy's input
    normalisation stays a valid bundle (no division by a zero half-range)."""
    from harvest_core.policies.bundle import bundle_bytes, read_bundle

    scenario = parse_scenario(_with(bounds=[[-5.0, 5.0], [0.0, 0.0]]))
    net = init_network(scenario, seed=0)
    assert bool((net.obs_scale > 0).all())
    bundle, _ = net.to_bundle()
    read_bundle(bundle_bytes(bundle))  # validates every tensor, obs_scale included
    report = evaluate(scenario, bundle, attacks=["action-uniform"], epsilons=[0.5], episodes=2, seed=0)
    for condition in report["conditions"]:
        positions = condition["sample_trajectory"]["positions"]
        assert len(positions) > 1 and all(p[1] == 0.0 for step in positions for p in step)
