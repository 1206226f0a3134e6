"""A scenario as it is written and sent (SPEC §1): every field, its bounds, the checks that name
the bad field. Loading, presets and hashing are the core's (harvest_core.sim.scenario)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Point = tuple[float, float]
# strict: JSON numbers only (ints are still taken as floats); true or "0.5" are errors.
# Magnitudes are bounded so that every number is valid for the whole pipeline, not just finite:
# a length above float32's range overflows a float32 policy's clamp to rho_max, and a rate
# parameter near 5e-324 or a distance near 1e308 makes a rate underflow to 0 (an infinite
# hover time). Within these bounds the ECT stays finite in float64 for any max_steps allowed
# (tests/core/test_core_scenario_bounds.py evaluates the corners).
MAX_LENGTH = 1e6  # coordinates, bounds, height, rho_max, arrive_tol
MIN_LENGTH = 1e-6  # height and rho_max
MAX_DATA = 1e12
RATE_RANGE = (1e-9, 1e12)  # bandwidth and k
MAX_STEPS = 1_000_000
Length = Annotated[float, Field(ge=MIN_LENGTH, le=MAX_LENGTH, allow_inf_nan=False, strict=True)]
NonNegLength = Annotated[float, Field(ge=0, le=MAX_LENGTH, allow_inf_nan=False, strict=True)]
RateParameter = Annotated[float, Field(ge=RATE_RANGE[0], le=RATE_RANGE[1], allow_inf_nan=False, strict=True)]
FiniteFloat = Annotated[float, Field(ge=-MAX_LENGTH, le=MAX_LENGTH, allow_inf_nan=False, strict=True)]
FinitePoint = tuple[FiniteFloat, FiniteFloat]
Termination = Literal["data", "arrival"]
TERMINATIONS: tuple[Termination, ...] = ("data", "arrival")


def json_integer(value: Any) -> Any:
    """A pydantic "before" check for an integer field: JSON has no integer type of its own (JSON
    Schema's `integer` is any number without a fraction), so 100.0 is 100; 100.5 and true stay
    errors (pydantic's own)."""
    if isinstance(value, bool):
        raise ValueError("must be an integer")
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def json_integers(data: Any, model: type[BaseModel]) -> Any:
    """`data` (a JSON object for `model`) with json_integer applied to each field `model` types
    as an integer (int or int | None), so that a strict model takes 3.0 there as 3."""
    if not isinstance(data, dict):
        return data
    ints = {name for name, f in model.model_fields.items() if f.annotation is int or f.annotation == int | None}
    return {k: json_integer(v) if k in ints and isinstance(v, float) else v for k, v in data.items()}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Target(_Strict):
    """A sensor node: where it is, how much data it holds, and its channel."""

    position: FinitePoint
    data: float = Field(ge=0, le=MAX_DATA, allow_inf_nan=False, strict=True, description="D_i, data to harvest")
    bandwidth: RateParameter = Field(description="B_i of the Shannon-Hartley rate")
    k: RateParameter = Field(description="K_i, the Friis constant")


class Agent(_Strict):
    """A drone: where it starts and where it must end."""

    start: FinitePoint
    final: FinitePoint


class Scenario(_Strict):
    """One harvesting problem. All numbers finite; see SPEC §1 for every constraint."""

    name: str = Field(default="unnamed", max_length=200)
    targets: list[Target] = Field(min_length=1)
    agents: list[Agent] = Field(min_length=1)
    height: Length
    rho_max: Length
    max_steps: int = Field(ge=1, le=MAX_STEPS, strict=True)
    arrive_tol: NonNegLength
    termination: Termination = Field(
        default="data",
        description=(
            "when an episode is done (SPEC §4): 'data' once every target is complete, the flight "
            "home accounted as travel_time (the paper's protocol); 'arrival' also needs every "
            "agent within arrive_tol of its destination"
        ),
    )
    bounds: tuple[tuple[FiniteFloat, FiniteFloat], tuple[FiniteFloat, FiniteFloat]] | None = Field(
        default=None,
        description=(
            "[[x_min, x_max], [y_min, y_max]], each min <= max (min = max pins that coordinate: the agents "
            "fly on a line), every start and final inside; null: unbounded"
        ),
    )

    _integral_steps = field_validator("max_steps", mode="before")(json_integer)

    @model_validator(mode="after")
    def _inside_bounds(self) -> Scenario:
        if self.bounds is None:
            return self
        # min = max is kept: SPEC §3.2's clamp to [a, a] pins that coordinate (a corridor), a
        # meaning of its own; min > max is an empty interval, where the clamp has none.
        for axis, (low, high) in enumerate(self.bounds):
            if not low <= high:
                raise ValueError(f"bounds[{axis}] must be [min, max] with min <= max")
        # Why: a destination outside the clamped area can never be reached, so every
        # episode would be scored as failed; that is a mistake in the scenario, not a result.
        for j, agent in enumerate(self.agents):
            for field in ("start", "final"):
                point = getattr(agent, field)
                if not all(lo <= c <= hi for c, (lo, hi) in zip(point, self.bounds, strict=True)):
                    raise ValueError(f"agents[{j}].{field} {list(point)} lies outside bounds")
        return self

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def n_targets(self) -> int:
        return len(self.targets)

    @property
    def obs_dim(self) -> int:
        return 2 * self.n_agents + self.n_targets
