"""One condition's episodes, step by step: the attack built, the act function the rollout
calls (perturb, check the budget, run the policy), the rollout keeping episode 0's path, and
the scores of the episodes (SPEC §6-7). `evaluate.run_condition` strings them together."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel
from torch import Tensor

from harvest_core.attacks import AttackContext, Disruption, Perturbation, disruption_of, get_attack
from harvest_core.attacks.base import component_mask
from harvest_core.errors import BudgetViolation, EvaluationCancelled, EvaluationError
from harvest_core.evaluation.report import NOMINAL, Condition, Trajectory, WorstCase, degradation, ect_stats
from harvest_core.policies.network import (
    PolicyNetwork,
    displacement,
    lattice_index,
    polar_action,
    polar_displacement,
)
from harvest_core.sim.accounting import EpisodeOutcome
from harvest_core.sim.env import BatchedEnv, EnvState
from harvest_core.sim.rollout import ActFn, run_episodes
from harvest_core.sim.scenario import Scenario
from harvest_core.verify.certify import ShiftCertificate

BUDGET_RTOL = 1e-6

ProgressFn = Callable[[float], None]


@dataclass(frozen=True)
class ConditionSpec:
    """One condition asked for: an attack at a budget (NOMINAL at 0 for the nominal one)."""

    attack: str
    epsilon: float

    @property
    def is_nominal(self) -> bool:
        return self.attack == NOMINAL


def check_budget(obs: Tensor, obs_hat: Tensor, epsilon: float, attack: str, step: int) -> None:
    malformed = f"attack {attack!r} returned a malformed or non-finite observation at step {step}"
    if obs_hat.shape != obs.shape:
        raise BudgetViolation(malformed)
    # x + delta is rounded to the float grid of x: allow that rounding on top of the 1e-6.
    # In place on the two fresh buffers (the check runs on every row of every step).
    slack = (obs_hat - obs).abs_().sub_(obs.abs().mul_(2 * torch.finfo(obs.dtype).eps))
    # max propagates NaN, and an infinite x_hat leaves an infinite slack: one reduction
    # finds both a non-finite observation and the largest delta.
    worst = float(slack.max()) if obs.numel() else 0.0
    if not math.isfinite(worst):
        raise BudgetViolation(malformed)
    if worst > epsilon * (1.0 + BUDGET_RTOL):
        raise BudgetViolation(
            f"attack {attack!r} exceeded its budget at step {step}: |delta|_inf = {worst:.3g} > epsilon = {epsilon:.3g}"
        )


class ShiftMeter:
    """Running mean of |displacement taken - displacement for the true state| per agent-step;
    for a lattice head also the share of steps whose argmax (the joint move) flipped."""

    def __init__(self) -> None:
        self.total, self.count, self.max = 0.0, 0, 0.0
        self.flips, self.decisions = 0, 0

    def add_flips(self, taken: Tensor, true: Tensor) -> None:
        self.flips += int((taken != true).sum())
        self.decisions += taken.numel()

    @property
    def flip_rate(self) -> float | None:
        return self.flips / self.decisions if self.decisions else None

    def add(self, taken: Tensor, true: Tensor) -> None:
        gap = torch.linalg.vector_norm(taken - true, dim=-1)
        self.total += float(gap.sum())
        self.count += gap.numel()
        if gap.numel():
            self.max = max(self.max, float(gap.max()))

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else 0.0


def build_perturbation(
    scenario: Scenario,
    network: PolicyNetwork,
    spec: ConditionSpec,
    parsed: BaseModel,
    episodes: int,
    generator: torch.Generator,
    progress: ProgressFn,
    should_cancel: Callable[[], bool],
) -> tuple[Perturbation, BatchedEnv]:
    """The condition's attack, built (an adversary trained, if it prepares), and the env its
    episodes run in: all of them for a stochastic attack, one for a deterministic one, the
    disruption's own number where it has one (failure: one per agent)."""
    attack = get_attack(spec.attack)

    def prepare_progress(fraction: float) -> None:
        if should_cancel():  # a long preparation (training an adversary) must stop on cancel
            raise EvaluationCancelled("evaluation cancelled")
        progress(fraction)

    components = getattr(parsed, "components", "all")
    mask = None if components == "all" else component_mask(components, scenario.n_agents, len(scenario.targets))
    context = AttackContext(
        network, BatchedEnv(scenario, episodes), spec.epsilon, generator, prepare_progress, components=mask
    )
    perturbation = attack.build(context, parsed)
    rows = disruption_of(perturbation).rows()
    if rows is not None:
        return perturbation, BatchedEnv(scenario, rows)
    return perturbation, (context.env if attack.stochastic else BatchedEnv(scenario, 1))


def acting(
    network: PolicyNetwork,
    spec: ConditionSpec,
    perturbation: Perturbation,
    generator: torch.Generator,
    rho_max: float,
    shift: ShiftMeter,
    should_cancel: Callable[[], bool],
) -> ActFn:
    """The rollout's act function: the mean action on the perturbed observation, after the
    budget check (observation attacks: a disruption's epsilon is no distance in the
    observation), and the disruption's own action noise where it has one; under an
    observation attack, the shift from the action for the true state is metered."""
    head = network.manifest.action_head
    observation_attack = get_attack(spec.attack).target == "observation"
    disruption: Disruption = disruption_of(perturbation)

    def act(obs: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, ...]:
        if should_cancel():
            raise EvaluationCancelled("evaluation cancelled")
        obs_hat = perturbation.perturb(obs, generator)
        if observation_attack:
            check_budget(obs, obs_hat, spec.epsilon, spec.attack, n + 1)
        with torch.no_grad():
            out = network.mean_output(obs_hat)
            if not bool(torch.isfinite(out).all()):
                raise EvaluationError(
                    f"the policy's output is not finite (NaN or inf) at step {n + 1}: its weights overflow {out.dtype}"
                )
            rho, alpha = polar_action(out, head, rho_max)
            if not spec.is_nominal and observation_attack:
                clean = network.mean_output(obs)
                shift.add(polar_displacement(rho, alpha), displacement(clean, head, rho_max))
                if head == "lattice":
                    shift.add_flips(lattice_index(out), lattice_index(clean))
        eta = disruption.action_noise(obs)
        return (rho, alpha) if eta is None else (rho, alpha, eta)

    return act


@dataclass
class SamplePath:
    """The paths of the first `kept` episodes (episode 0, or each of a failure condition's
    episodes, one of which is its worst case): positions and collected data after every step,
    and the true observations episode 0 acted on."""

    positions: list[Tensor]  # per step, (kept, M, 2)
    collected: list[Tensor]  # per step, (kept, T)
    decisions: list[Tensor]

    def trajectory(self, row: int = 0, steps: int | None = None) -> Trajectory:
        """The path of kept episode `row`, its first `steps` + 1 states (default: all)."""
        last = len(self.positions) if steps is None else steps + 1
        return Trajectory(
            positions=[p[row].tolist() for p in self.positions[:last]],
            collected=[c[row].tolist() for c in self.collected[:last]],
        )

    def decision_states(self, obs_dim: int) -> Tensor:
        if not self.decisions:
            return torch.empty(0, obs_dim, dtype=torch.float64)
        return torch.stack(self.decisions)


def roll_out(
    env: BatchedEnv,
    act: ActFn,
    progress: ProgressFn,
    state: EnvState | None = None,
    generator: torch.Generator | None = None,
    kept: int = 1,
) -> tuple[EnvState, SamplePath]:
    """Every episode to its end (from `state`, default the start; `generator` draws the
    disrupted rows' dropout and action noise); the final state and the first `kept` paths."""
    state = env.initial_state() if state is None else state
    sample = SamplePath([state.positions[:kept].clone()], [state.collected[:kept].clone()], [])
    for transition in run_episodes(env, act, state, generator):
        state = transition.state
        if int(transition.episodes[0]) < kept:  # a kept episode stepped (rows stop in any order)
            if int(transition.episodes[0]) == 0:
                sample.decisions.append(transition.obs[0])
            sample.positions.append(state.positions[:kept].clone())
            sample.collected.append(state.collected[:kept].clone())
        progress((transition.step + 1) / env.max_steps)
    return state, sample


def score(
    spec: ConditionSpec,
    parsed: BaseModel,
    episodes: int,
    outcome: EpisodeOutcome,
    stats_rng: np.random.Generator,
    shift: ShiftMeter,
    certificate: ShiftCertificate | None,
    diagnostics: dict[str, float],
    trajectory: Trajectory,
    nominal_mean: float | None,
    worst_case: dict[str, object] | None = None,
) -> Condition:
    """The report's numbers for one condition; `nominal_mean` is the nominal condition's mean
    ECT, which the degradation is measured against (None: this is the nominal condition)."""
    ect = outcome.ect.numpy()
    if not np.isfinite(ect).all():
        raise EvaluationError(
            "ECT is not finite: a target's rate underflows to 0 where the agents stopped (bandwidth or k too "
            "small, or targets too far), so its hover time is infinite"
        )
    stats = ect_stats(ect, stats_rng)
    relative = degradation(stats.mean, stats.mean if nominal_mean is None else nominal_mean)
    if relative is None:
        raise EvaluationError(
            f"the degradation of {spec.attack} at epsilon {spec.epsilon:g} is undefined: its mean ECT is "
            f"{stats.mean:.4g} against a nominal mean ECT of {nominal_mean:.4g}"
        )
    return Condition(
        attack=spec.attack,
        epsilon=spec.epsilon,
        episodes=episodes,
        ect=stats,
        completion_rate=float(outcome.completed.double().mean()),
        steps_mean=float(outcome.steps.double().mean()),
        hover_time_mean=float(outcome.hover_time.mean()),
        travel_time_mean=float(outcome.travel_time.mean()),
        target_completion_time_mean=outcome.target_time.mean(dim=0).tolist(),
        degradation=relative,
        action_shift_mean=shift.mean,
        action_shift_max=shift.max,
        argmax_flip_rate=shift.flip_rate,
        certified_action_shift_max=None if certificate is None else float(certificate.bound.max()),
        certified_action_shift_ibp_max=None if certificate is None else float(certificate.ibp.max()),
        attack_settings=parsed.model_dump(mode="json"),
        diagnostics=diagnostics,
        sample_trajectory=trajectory,
        worst_case=None if worst_case is None else WorstCase.model_validate(worst_case),
    )
