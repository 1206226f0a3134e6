"""The evaluation report as it is sent and stored (SPEC §7): its models. The statistics that fill
it are the core's (harvest_core.evaluation.report)."""

from __future__ import annotations

from pydantic import BaseModel, Field, SerializerFunctionWrapHandler, model_serializer

from harvest_wire.scenario import Termination

CI_METHOD = (
    "percentile bootstrap of the mean ECT, 2000 resamples, indices from a SplitMix64 stream seeded from the"
    " evaluation seed"
)
BOOTSTRAP_RESAMPLES = 2000
# A report's seed is 0..MAX_SEED wherever it is given (the CLI, the API, evaluate): it is
# hashed into every condition's seed, and one range means one answer to "is this seed valid".
MAX_SEED = 2**63 - 1
# The attack name of the nominal condition (no perturbation, epsilon 0), first in every report.
NOMINAL = "none"


def condition_label(attack: str, epsilon: float, *, short: bool = False) -> str:
    """ "nominal" for the nominal condition, else "pgd at epsilon 0.05" ("pgd ε=0.05" short)."""
    if attack == NOMINAL:
        return "nominal"
    return f"{attack} ε={epsilon:g}" if short else f"{attack} at epsilon {epsilon:g}"


class RadiusProbe(BaseModel):
    epsilon: float
    passed: bool
    value: float | None = Field(None, description="certified bound at this epsilon (certified probes only)")


class RadiusResult(BaseModel):
    attack: str
    tolerance: float
    max_epsilon: float
    robustness_radius: float = Field(description="largest epsilon found at which the gate passed under the attack")
    bracket: tuple[float, float | None] = Field(
        description="[passed, failed]; failed is null when the gate passed at max_epsilon"
    )
    probes: list[RadiusProbe]
    certified_max_shift: float | None = Field(description="the action-shift bound the certified radius is for")
    certified_radius: float | None = Field(
        description="largest epsilon found at which the certificate proves every action shift <= certified_max_shift "
        "on the nominal trajectory"
    )
    certified_bracket: tuple[float, float | None] | None
    certified_probes: list[RadiusProbe]


class EctStats(BaseModel):
    mean: float
    std: float = Field(description="ddof 1; 0 for one episode")
    min: float
    max: float
    p50: float
    p95: float
    ci95: tuple[float, float] = Field(description="95% interval of the mean (see the report's ci_method)")


class Trajectory(BaseModel):
    positions: list[list[list[float]]] = Field(description="N+1 rows of M [x, y] points")
    collected: list[list[float]] = Field(description="N+1 rows of T collected amounts")


class WorstCase(BaseModel):
    """What produced a deterministic disruption's worst case (SPEC §6b), so a reader can replay it."""

    ect: float = Field(description="the worst case's ECT")
    agent: int | None = Field(
        None, exclude_if=lambda v: v is None, description="failure: the agent that stops (0-based)"
    )
    step: int | None = Field(
        None, exclude_if=lambda v: v is None, description="failure: the step at whose start it stops (1-based)"
    )
    delay: int | None = Field(None, exclude_if=lambda v: v is None, description="delay: the steps of latency")
    factors: dict[str, list[float] | float] | None = Field(
        None,
        exclude_if=lambda v: v is None,
        description="environment-worst: the factors of the chosen parameters, one per target for k, bandwidth and "
        "data, one for height; the scenario with them applied, evaluated nominally, gives `ect`",
    )
    trajectory: Trajectory | None = Field(
        None,
        exclude_if=lambda v: v is None,
        description="the worst episode's path when it is not the sample trajectory (failure)",
    )


class Condition(BaseModel):
    attack: str
    epsilon: float
    episodes: int
    ect: EctStats
    completion_rate: float
    steps_mean: float
    hover_time_mean: float
    travel_time_mean: float
    target_completion_time_mean: list[float]
    degradation: float = Field(description="mean ECT / nominal mean ECT - 1")
    action_shift_mean: float = Field(
        description="mean over steps and agents of |displacement taken - displacement for the true state|"
    )
    action_shift_max: float = Field(
        0.0, description="largest per-agent |displacement taken - displacement for the true state| over every step"
    )
    argmax_flip_rate: float | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="lattice head, attacked conditions: share of steps at which the argmax (the joint move) on the "
        "perturbed observation differs from the one on the true state",
    )
    certified_action_shift_max: float | None = Field(
        None,
        description="proved upper bound (IBP or tighter, the smaller per state) of the per-agent action shift over the "
        "epsilon-ball, maximised over the nominal trajectory's states (SPEC §6); null for the nominal "
        "condition",
    )
    certified_action_shift_ibp_max: float | None = Field(
        None, description="the same bound by interval bound propagation alone (looser), for comparison"
    )
    certified_ect_max: float | None = Field(
        None,
        description="SPEC §6c, only when certify_ect was asked: proved upper bound on the ECT over every perturbation "
        "sequence within epsilon on the attack's components; null when completion was not proved",
    )
    certified_ect_reason: str | None = Field(None, description="why certified_ect_max is null")
    attack_settings: dict[str, object] = Field(default_factory=dict)
    diagnostics: dict[str, float] = Field(default_factory=dict)
    sample_trajectory: Trajectory
    worst_case: WorstCase | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="deterministic disruptions (SPEC §6b: action-optimal, delay, environment-worst, failure): the "
        "worst case and what produced it",
    )

    @model_serializer(mode="wrap")
    def _certified_only_when_asked(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        # The certified ECT is there when it was asked for (set, even to null), as SPEC §6c has it.
        data = handler(self)
        if "certified_ect_max" not in self.model_fields_set:
            data.pop("certified_ect_max", None)
            data.pop("certified_ect_reason", None)
        return data

    @property
    def is_nominal(self) -> bool:
        return self.attack == NOMINAL

    @property
    def label(self) -> str:
        """How messages name the condition: "nominal", or "pgd at epsilon 0.05"."""
        return condition_label(self.attack, self.epsilon)

    @property
    def short_label(self) -> str:
        """How a chart's legend or a table's row names it: "nominal", or "pgd ε=0.05"."""
        return condition_label(self.attack, self.epsilon, short=True)


class GateCheck(BaseModel):
    attack: str
    epsilon: float
    metric: str
    value: float | None
    threshold: float
    passed: bool
    message: str


class GateResult(BaseModel):
    passed: bool
    checks: list[GateCheck]
    thresholds: dict[str, float | int | bool | str] = Field(
        default_factory=dict,
        description="the gate that applied: every threshold set (a preset expanded), use_ci_bound, and the preset "
        "named, if any; empty in reports from before it was recorded",
    )


class Reference(BaseModel):
    """How good the nominal ECT is (SPEC v2 §7): against the best plan known and a proved bound."""

    lower_bound: float = Field(description="SPEC §4 lower bound: no policy or plan does better")
    best_known_ect: float = Field(description="least ECT known for the scenario (a plan run now, or this policy)")
    best_known_source: str
    optimality_gap: float = Field(description="nominal mean ECT / best_known_ect - 1")
    lower_bound_gap: float = Field(
        description="nominal mean ECT / lower_bound - 1: a proved upper bound on the true gap"
    )
    # SPEC v3 §4: `harvest bound`'s proved bound, where the reference computed it.
    proved_lower_bound: float | None = Field(
        default=None,
        exclude_if=lambda value: value is None,
        description="`harvest bound`'s proved lower bound (>= lower_bound): no policy or plan does better",
    )
    proved_optimality_gap: float | None = Field(
        default=None,
        exclude_if=lambda value: value is None,
        description="nominal mean ECT / proved_lower_bound - 1: a proved upper bound on the true gap, tighter",
    )
    warning: str | None = Field(
        default=None,
        exclude_if=lambda value: value is None,
        description="there when the reference plan was no better than the policy itself (the gap is then 0 by "
        "construction)",
    )


class ComparedCondition(BaseModel):
    """One condition of the challenger beside the baseline's (champion against challenger)."""

    attack: str
    epsilon: float
    baseline_ect_mean: float
    baseline_ect_ci95: tuple[float, float]
    baseline_completion_rate: float
    ect_mean: float
    ect_ci95: tuple[float, float]
    completion_rate: float
    delta: float = Field(description="mean ECT - baseline mean ECT (time units; positive: slower than the baseline)")
    relative_delta: float = Field(description="mean ECT / baseline mean ECT - 1")
    verdict: str = Field(
        description="worse (95% interval entirely above the baseline's), better (entirely below) or ~ (overlapping)"
    )


class BaselineComparison(BaseModel):
    source: str = Field(description="where the baseline came from: a report file or an evaluation id")
    policy_sha256: str = Field(description="the baseline's policy")
    conditions: list[ComparedCondition]


class WorstCaseBracket(BaseModel):
    epsilon: float
    components: str = Field(description="the observation components perturbed (SPEC §6)")
    attack: str | None = Field(description="the attack whose worst episode is the lower end")
    bracket: tuple[float | None, float | None] = Field(
        description="[strongest attack's ECT (its worst episode), certified upper bound (null: not proved)]"
    )
    reason: str | None = Field(None, description="why the upper end is null")


class CertifiedEctSummary(BaseModel):
    """SPEC §6c: the true worst-case ECT bracketed per epsilon, and the certified completion radius."""

    method: str
    worst_case_bracket: list[WorstCaseBracket]
    certified_completion_radius: float = Field(
        description="largest epsilon found (on components 'all') at which completion within max_steps is proved"
    )
    radius_bracket: tuple[float, float | None] = Field(description="[proved, not proved]; null when proved at the max")
    radius_probes: list[RadiusProbe]


class Report(BaseModel):
    scenario_sha256: str
    policy_sha256: str
    seed: int
    episodes: int
    version: str
    termination: Termination = Field(description="the scenario's termination rule (SPEC §4): data or arrival")
    ci_method: str = CI_METHOD
    conditions: list[Condition]
    # SPEC §7: there only when a reference was asked for (the CLI and the API alike).
    reference: Reference | None = Field(default=None, exclude_if=lambda value: value is None)
    gate: GateResult | None = None
    baseline: BaselineComparison | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="present when evaluated against a baseline (champion against challenger): both columns and the "
        "deltas per condition",
    )
    certified_argmax_margin: float | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="lattice head only: an epsilon (bisection of log eps on [1e-6, 10]) at which the chosen joint move "
        "provably cannot change anywhere in the ball, at every state of the nominal trajectory (CROWN on the output "
        "differences); 0 when a state is a near tie",
    )
    robustness_radius: RadiusResult | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="present when a radius was asked for: bisection on epsilon under one attack "
        "(see harvest_core.evaluation.radius)",
    )
    certified_ect: CertifiedEctSummary | None = Field(
        None,
        exclude_if=lambda value: value is None,
        description="present when certify_ect was asked for (SPEC §6c): the worst-case brackets per epsilon and the "
        "certified completion radius",
    )
