"""The settings of a training run: PPOConfig and the three it holds (PenaltyConfig,
SmoothingConfig, DisruptionConfig), with the defaults used for the shipped policies.

Each field is documented by the string under it (as in CleanRL's `Args`); `field_docs` reads
those strings, and `harvest train` builds its options and their help from the fields and their
docs, so a knob is defined and described once. Without torch: `harvest --help` imports this.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import textwrap
from dataclasses import dataclass, field
from typing import Any, Literal

from harvest_core.training import PENALTIES, PenaltyKind


@dataclass(frozen=True)
class PenaltyConfig:
    """Terminal penalty of an episode that ends (done, or out of training steps).

    lagrangian: lambda_travel * travel_time + lambda_data * ||D - d||_2 (SPEC §4). Under the
        default `termination: "data"` an episode that is done pays exactly its travel_time at
        lambda_travel = 1 (the default), so its return is -ECT: training optimises the number
        the evaluation reports. The authors use 20 (and 10 on the data left), which prices the
        flight home at 20x what ECT charges for it; under "data" that buys policies that fly
        home before they finish (16.00 against 14.04 on paper-4-targets at horizon 17,
        docs/results.md).
        Under "arrival" a large lambda_travel is what makes finishing beat failing (paper:
        "choosing the Lagrange multipliers sufficiently large"); pass 20 there.
    large: a constant `large_penalty` whenever the episode is not done (100 = the evaluation
        horizon, the paper's "large terminal penalty").
    none: no terminal term, only -1 per step.
    """

    kind: PenaltyKind = "lagrangian"
    """terminal penalty (SPEC §4): lagrangian, large or none"""
    lambda_travel: float = 1.0
    """Lagrangian weight on travel_time (1: the return of a done episode is -ECT; the authors use 20)"""
    lambda_data: float = 10.0
    """Lagrangian weight on ||D - d||_2, the data left"""
    large_penalty: float = 100.0
    """the constant of the `large` penalty"""

    def __post_init__(self) -> None:
        if self.kind not in PENALTIES:
            raise ValueError(f"unknown penalty {self.kind!r}; known: {', '.join(PENALTIES)}")


@dataclass(frozen=True)
class SmoothingConfig:
    """SR²L smoothing (training/smoothing.py): an adversary inside the L-inf ball of radius
    epsilon, trained against the actor, whose divergence the actor then pays coef times."""

    epsilon: float = 0.05
    """radius of the training perturbation ball, in raw observation units (paper: 0.05)"""
    coef: float = 5.0
    """weight of the divergence in the actor loss"""
    adversary_lr: float = 1e-3
    """Adam step size of the adversary"""
    adversary_steps: int = 1
    """gradient-ascent steps of the adversary per PPO minibatch"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the adversary's MLP"""


# The disruptions a training mixture can hold, with the meaning of epsilon SPEC §6b gives each:
# (what it is, the check of a value). The worst-case ones (environment-worst, failure's worst
# agent, action-optimal) are the adversarial option's business, not components.
TRAINABLE_DISRUPTIONS: dict[str, tuple[str, Any]] = {
    "action-uniform": ("a distance >= 0", lambda e: e >= 0),
    "delay": ("a whole number of steps >= 1", lambda e: e >= 1 and float(e).is_integer()),
    "dropout": ("a probability in [0, 1)", lambda e: 0 <= e < 1),
    "environment-uniform": ("a relative half-width in [0, 1)", lambda e: 0 <= e < 1),
    "failure": ("a fraction in (0, 1]", lambda e: 0 < e <= 1),
    "uniform": ("a distance >= 0", lambda e: e >= 0),
}
# The components the adversarial search has worst cases of (training/worst_cases.py).
SEARCHED_DISRUPTIONS = ("environment-uniform", "failure")


def parse_component(text: str) -> tuple[str, float]:
    """NAME:EPS -> (name, epsilon), with SPEC §6b's meaning of epsilon checked.

    Raises:
        ValueError: an unknown name, no ':', or an epsilon outside its meaning (one line)."""
    name, sep, value = text.partition(":")
    if not sep:
        raise ValueError(f"{text!r}: a disruption is NAME:EPS, e.g. environment-uniform:0.15")
    if name not in TRAINABLE_DISRUPTIONS:
        raise ValueError(
            f"{text!r}: cannot train under {name!r}; known: {', '.join(TRAINABLE_DISRUPTIONS)} "
            "(worst cases: --disrupt-adversarial-every; observation attacks: --smooth)"
        )
    try:
        epsilon = float(value)
    except ValueError:
        raise ValueError(f"{text!r}: epsilon {value!r} is not a number") from None
    meaning, check = TRAINABLE_DISRUPTIONS[name]
    if not (math.isfinite(epsilon) and check(epsilon)):
        raise ValueError(f"{text!r}: epsilon of {name} is {meaning}")
    return name, epsilon


@dataclass(frozen=True)
class DisruptionConfig:
    """Training under the disruptions of SPEC §6b (training/disruption_mixture.py): a mixture
    drawn per episode row, at its first start and again at every autoreset. A row runs
    undisrupted with probability nominal_share; otherwise it runs one component of the
    mixture, picked uniformly, with that component's own draw (environment factors, the
    failing agent, ...). The policy still observes only SPEC §5's observation.

    The adversarial option (RARL / RRLS's worst case over the uncertainty set): every
    adversarial_every updates the current deterministic policy is evaluated on vertices of
    each environment component's box and on every failure case (agent x the component's
    step); afterwards adversarial_share of those components' episodes replay the worst cases
    found (the adversarial_keep highest ECTs), the rest keep the component's own draw.
    """

    components: tuple[str, ...] = ()
    """the mixture's components, NAME:EPS with evaluation's names and meanings of epsilon (SPEC
    §6b): action-uniform:DIST, delay:STEPS, dropout:P, environment-uniform:R, failure:F,
    uniform:EPS (observation noise); e.g. environment-uniform:0.15 failure:0.3 delay:1
    action-uniform:0.05"""
    nominal_share: float = 0.25
    """probability that an episode row runs undisrupted (drawn at every start of the row)"""
    adversarial_every: int = 0
    """updates between worst-case searches over the environment boxes and failure cases (0: off)"""
    adversarial_share: float = 0.5
    """share of the environment and failure components' episodes that replay the worst cases found"""
    adversarial_keep: int = 16
    """worst cases kept per component (the highest ECTs of the last search)"""
    adversarial_vertices: int = 512
    """environment-box vertices evaluated per search: all of them when the box has at most this many, else
    this many drawn at random plus the worst kept from the last search"""
    best_nominal_max: float | None = None
    """keep_best considers only the evaluations whose nominal ECT is at most this (none: all), so that
    robustness is not bought with more than a chosen nominal cost"""
    nominal_share_step: float = 0.0
    """dual step of the constraint nominal ECT <= best_nominal_max: at each evaluation the share of undisrupted
    episodes moves by this x (nominal ECT / cap - 1), within [nominal_share, 0.95] (0: the share stays fixed)"""
    best_worst_weight: float = 0.0
    """weight w of the adversarial search's worst ECT (the highest over its components) in keep_best's
    score: (1 - w) x the nominal/evaluation-set score + w x the worst; with w > 0 only the updates that
    search (every adversarial_every, and the last) are candidates"""
    best_worst_max: tuple[str, ...] = ()
    """NAME:EPS=RATIO bounds, e.g. environment-uniform:0.1=1.5 failure:0.5=2.5: keep_best considers only the
    updates whose adversarial search found each named component's worst ECT at most RATIO x their nominal
    ECT (a gate's bars on the worst case; with best_nominal_max, both must hold); only searching updates,
    and the last, which then searches too, are candidates"""
    privileged_critic: bool = False
    """the critic also reads what each training row's disruption hides from the policy (its world factors,
    which agent stops and when, delay, dropout, action and observation noise) and the true observation: an
    asymmetric critic (Pinto et al. 2018) whose advantages do not carry the spread of values across worlds;
    training only, never the policy's input, not in the bundle (training/privileged_critic.py)"""
    eval_episodes: int = 64
    """episodes of the fixed disrupted evaluation set (drawn once from the mixture, replayed at each
    nominal evaluation with the mean action); its mean ECT is logged as eval_disrupted_ect"""

    def __post_init__(self) -> None:
        if not self.components:
            raise ValueError("--disrupt needs at least one NAME:EPS")
        for text in self.components:
            parse_component(text)
        for name in ("nominal_share", "adversarial_share", "best_worst_weight"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], not {getattr(self, name)}")
        if self.nominal_share_step and self.best_nominal_max is None:
            raise ValueError("nominal_share_step adapts the share to best_nominal_max: set it")
        if self.best_worst_weight and not self.adversarial_every:
            raise ValueError("best_worst_weight needs the adversarial search: set adversarial_every")
        bounds = self.worst_bounds  # parses them: a malformed one is refused here
        if bounds and not self.adversarial_every:
            raise ValueError("best_worst_max needs the adversarial search: set adversarial_every")
        searched = {f"{name}:{eps:g}" for name, eps in self.parsed if name in SEARCHED_DISRUPTIONS}
        for key in bounds:
            if key not in searched:
                raise ValueError(
                    f"best_worst_max {key}: not a searched component of the mixture "
                    f"({', '.join(sorted(searched)) or 'none: only environment-uniform and failure are searched'})"
                )
        if self.nominal_share == 1:
            raise ValueError("nominal_share 1 never disrupts: drop --disrupt instead")

    @property
    def parsed(self) -> tuple[tuple[str, float], ...]:
        """(name, epsilon) of each component, in the order given."""
        return tuple(parse_component(text) for text in self.components)

    @property
    def worst_bounds(self) -> dict[str, float]:
        """best_worst_max as {"NAME:EPS" (the curve's worst_ column suffix): ratio}.

        >>> DisruptionConfig(("failure:0.5",), adversarial_every=5, best_worst_max=("failure:0.5=2.5",)).worst_bounds
        {'failure:0.5': 2.5}
        """
        out: dict[str, float] = {}
        for text in self.best_worst_max:
            component, sep, ratio = text.rpartition("=")
            if not sep:
                raise ValueError(f"best_worst_max {text!r}: not NAME:EPS=RATIO")
            name, eps = parse_component(component)
            try:
                value = float(ratio)
            except ValueError:
                raise ValueError(f"best_worst_max {text!r}: ratio {ratio!r} is not a number") from None
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"best_worst_max {text!r}: the ratio must be a positive number")
            out[f"{name}:{eps:g}"] = value
        return out


@dataclass(frozen=True)
class PPOConfig:
    """Every knob of a run, with the defaults used for the shipped policies; samples per update
    are num_envs x rollout_steps (128 x 32 = 4096)."""

    total_steps: int = 4_500_000
    """env steps in all (one step of one parallel episode counts 1)"""
    seed: int = 0
    """seeds the networks' initialisation and every sample and shuffle of the run"""
    num_envs: int = 128
    """parallel training episodes"""
    rollout_steps: int = 32
    """steps of each parallel episode per update"""
    train_max_steps: int = 30
    """training episode horizon, shorter than the scenario's (100) because the paper gives the
    agents "a rough estimate of the completion time": an episode that has not harvested
    everything by then ends with the terminal penalty on what is left. Under SPEC v2's "data"
    rule most training episodes end done well before it; the shipped policies use 22
    (paper-4-targets) and 25 (paper-5-targets), about twice the steps their episodes take.
    Under "arrival" it mattered a lot (docs/results.md, SPEC v1)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation"""
    lr: float = 1e-3
    """Adam learning rate (of the first update, when annealed)"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to 0 over the run"""
    update_epochs: int = 5
    """passes over each rollout per update"""
    num_minibatches: int = 2
    """minibatches each pass splits the rollout into"""
    clip_coef: float = 0.2
    """PPO's clipping range of the probability ratio (and of the value, with clip_vloss)"""
    clip_vloss: bool = False
    """clip the value loss as PPO's reference implementation does"""
    vf_coef: float = 0.5
    """weight of the value loss"""
    ent_coef: float = 0.0
    """weight of the entropy bonus"""
    max_grad_norm: float = 0.5
    """global gradient-norm clipping"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    reward_scale: float = 0.02
    """rewards are multiplied by this: fixed, not running, so value targets stay comparable
    across the run while returns move from about -400 to -16"""
    bootstrap_truncated: bool = False
    """bootstrap the value at the training horizon; False treats the horizon as the end of the
    MDP, since the terminal penalty already prices what is left (the paper's Problem 1)"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the actor (the bundle's network)"""
    critic_hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the critic"""
    activation: Literal["tanh", "relu"] = "tanh"
    """activation of both networks: tanh or relu"""
    action_head: Literal["polar_clip", "unit_squash"] = "polar_clip"
    """how the actor's output becomes (rho, alpha) per agent (SPEC §5)"""
    init_log_std: float = -0.5
    """initial log std of the Gaussian policy"""
    log_std_final: float | None = -4.0
    """none learns the log std (CleanRL); a number anneals it linearly from init_log_std to this
    value over the run instead, so that the sampled actions end the run as precise as the mean
    action that is evaluated (with polar_clip, a wide Gaussian also biases rho upwards near 0)"""
    rho_log_std_offset: float = 0.0
    """added to the log std of polar_clip's rho outputs (at the start and along the schedule): explores the
    speed wider than the heading, whose noise the policy would otherwise learn to hedge against"""
    init_rho_bias: float = 0.75
    """initial mean rho output; 0 would put half of polar_clip's samples at rho 0"""
    rho_bound_coef: float = 0.0
    """weight of the penalty on polar_clip's mean rho outputs beyond [0, rho_max] (losses.rho_bound_loss):
    with 0, a mean far above the speed limit has no gradient towards slowing down (docs/robust-training.md)"""
    penalty: PenaltyConfig = field(default_factory=PenaltyConfig)
    """the terminal penalty (PenaltyConfig)"""
    smooth: SmoothingConfig | None = None
    """SR²L smoothing (SmoothingConfig), or none"""
    disrupt: DisruptionConfig | None = None
    """training under SPEC §6b disruptions (DisruptionConfig), or none"""
    init_from: str | None = None
    """a policy bundle (.safetensors) to start from instead of a fresh network: its actor, critic and
    normalisation (fine-tuning; the log std follows init_log_std); needs the same architecture"""
    eval_every: int = 5
    """updates between deterministic nominal-ECT evaluations (exact simulator, the scenario's
    own max_steps, mean action)"""
    keep_best: bool = True
    """write the evaluated parameters with the lowest nominal ECT (with --disrupt: the lowest mean ECT of
    the nominal episode and the disrupted evaluation set, weighted by nominal_share), not the last ones"""
    log_every: int = 10
    """updates between progress lines"""
    checkpoint_every: int = 50
    """updates between checkpoints"""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def num_updates(self) -> int:
        return max(1, math.ceil(self.total_steps / self.batch_size))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PPOConfig:
        data = dict(data)
        data["penalty"] = PenaltyConfig(**data["penalty"])
        if data.get("smooth") is not None:
            data["smooth"] = SmoothingConfig(**{**data["smooth"], "hidden": tuple(data["smooth"]["hidden"])})
        if data.get("disrupt") is not None:
            saved = data["disrupt"]
            data["disrupt"] = DisruptionConfig(
                **{
                    **saved,
                    "components": tuple(saved["components"]),
                    "best_worst_max": tuple(saved.get("best_worst_max", ())),
                }
            )
        for key in ("hidden", "critic_hidden"):
            data[key] = tuple(data[key])
        return cls(**data)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the string under it in the class body, on one line; {} where the source
    is not installed (the options then go without help rather than fail)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    body = ast.parse(textwrap.dedent(source)).body[0]
    assert isinstance(body, ast.ClassDef)
    docs: dict[str, str] = {}
    for node, after in zip(body.body, body.body[1:], strict=False):
        is_field = isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
        if (
            is_field
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())  # type: ignore[union-attr]
    return docs
