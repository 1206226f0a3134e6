"""What a request asks the evaluation for beyond its conditions: a gate's thresholds (GateSpec,
applied by harvest_core.evaluation.gate) and a radius search (RadiusSpec, run by
harvest_core.evaluation.radius)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# What `"preset": "default"` stands for (before a gate said only what it was given, every gate
# had these two).
DEFAULT_THRESHOLDS: dict[str, float] = {"max_degradation": 0.1, "min_completion_rate": 0.95}
GATE_PRESETS: dict[str, dict[str, float]] = {"default": DEFAULT_THRESHOLDS}


class GateSpec(BaseModel):
    """Thresholds; only those given apply (an absent or null one switches its metric off)."""

    # strict: JSON types as given (an integer is a number; "0.1" and true are not).
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    preset: Literal["default"] | None = Field(
        None,
        description='"default": max_degradation 0.1 and min_completion_rate 0.95, unless given otherwise here',
    )
    # > -1: an ECT is positive, so a degradation is always above -1 and a bound at or below
    # it is a gate that can never pass.
    max_degradation: float | None = Field(
        None,
        gt=-1,
        allow_inf_nan=False,
        description="largest allowed relative ECT increase over nominal (0.1 = 10%); above -1",
    )
    min_completion_rate: float | None = Field(
        None, ge=0, le=1, allow_inf_nan=False, description="smallest allowed share of completed episodes"
    )
    max_ect: float | None = Field(None, gt=0, allow_inf_nan=False, description="largest allowed ECT, in time units")
    max_optimality_gap: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="largest allowed nominal mean ECT / best known ECT - 1 (needs a reference)",
    )
    max_certified_action_shift: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="largest allowed certified bound on the per-agent action shift (same units as positions)",
    )
    max_certified_ect: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="largest allowed certified worst-case ECT (SPEC §6c; needs certify_ect): a proof over every "
        "perturbation sequence, not a measurement",
    )
    max_relative_increase: float | None = Field(
        None,
        gt=-1,
        allow_inf_nan=False,
        description="largest allowed ECT / baseline mean ECT - 1 per condition (needs a baseline)",
    )
    max_worse_conditions: int | None = Field(
        None,
        ge=0,
        description="largest allowed number of conditions whose ECT interval lies entirely above the baseline's "
        "(needs a baseline)",
    )
    use_ci_bound: bool = Field(True, description="judge ECT by the upper end of its 95% interval, not the mean")

    @model_validator(mode="before")
    @classmethod
    def _expand_preset(cls, data: Any) -> Any:
        # The preset's thresholds under the ones given (an explicit null still switches one off).
        if isinstance(data, dict) and data.get("preset") in GATE_PRESETS:
            return {**GATE_PRESETS[data["preset"]], **data}
        return data

    def thresholds(self) -> dict[str, Any]:
        """The gate that applies: every threshold set, use_ci_bound, and the preset if one was named."""
        return self.model_dump(exclude_none=True)

    def active(self) -> list[str]:
        """Names of the thresholds set."""
        return [name for name in self.thresholds() if name not in ("preset", "use_ci_bound")]


class RadiusSpec(BaseModel):
    """What to search: the attack, the largest epsilon worth trying, the bracket's width."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)  # JSON types as given

    attack: str = Field(max_length=64, description="the attack whose radius to find (not 'none')")
    max_epsilon: float = Field(0.2, gt=0, le=10, allow_inf_nan=False, description="upper end of the search")
    tolerance: float = Field(
        0.005,
        gt=0,
        le=10,
        allow_inf_nan=False,
        description=(
            "stop when the bracket is this narrow; at or above max_epsilon the search is one probe at "
            "max_epsilon (radius max_epsilon if the gate passes there, else 0)"
        ),
    )
    max_shift: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="action-shift bound for the certified radius (default: the gate's max_certified_action_shift; "
        "none: no certified radius)",
    )
