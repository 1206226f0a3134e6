"""Double DQN on the lattice of joint moves (the paper's DDQN baseline, Sec. IV).

Actions: every agent picks one of {north, east, south, west, hover} with step rho_max (the
same moves as `astar.MOVES`, agent 0 the most significant digit of the joint index, as
`astar.joint_moves` numbers them), so there are 5^M joint actions (125 for the presets), one
output of the Q-network each. Rewards are the training rewards of SPEC §4: -1 per step and,
when the episode ends (the scenario's termination rule, or the training horizon), the
Lagrangian penalty lambda_1 travel_time + lambda_2 ||D - d||_2 (1 and 10 by default; the
authors' lambda_1 = 20 is `--lambda-travel 20`, see DDQNConfig).

Double DQN (van Hasselt et al. 2016): the online network picks the next action, the target
network values it,  y = r + gamma (1 - end) Q_target(s', argmax_a Q_online(s', a)),  with a
Huber loss, a replay buffer, epsilon-greedy exploration decayed linearly, and a hard target
update every `target_every` gradient steps. Episodes are run by `rollout.run_autoreset`, the
trainer's one rollout, on E environments at once.

The trained network is saved as a SPEC §5 policy bundle with action_head `lattice` (its
Q-values are the outputs the head takes the argmax of), never as a pickle, so `harvest
evaluate` scores it under every attack; the training configuration rides along in the
bundle's metadata (`harvest.ddqn`). The lattice head numbers the joint moves its own way
(north, south, east, west, hover; agent 0 the least significant digit), so the output layer's
rows are permuted on the way (`bundle_order`). The trainer normalises its input in float64
and a float32 bundle's network in float32, so their Q-values agree to float32 rounding and
their argmax wherever two Q-values are not within that rounding of each other (a test checks
the bundle's ECT against the greedy replay's).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from harvest_core.errors import HarvestError
from harvest_core.planning.astar import MOVE_NAMES, joint_moves
from harvest_core.planning.optimize import Adam
from harvest_core.policies.bundle import PolicyBundle, PolicyManifest, encode_bundle, load_bundle, read_bundle
from harvest_core.policies.network import LATTICE_DIGIT_NAMES
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play, run_autoreset
from harvest_core.sim.scenario import Scenario
from harvest_core.training.rewards import PenaltyConfig, step_rewards

MANIFEST_KEY = "harvest.ddqn"  # the training configuration, in the bundle's metadata
QParams = dict[str, Tensor]


def bundle_order(n_agents: int) -> Tensor:
    """For each lattice-head index n, the DDQN's index of the same joint move.  -> (5^M,) int64"""
    order = []
    for n in range(5**n_agents):
        ddqn = 0
        for j in range(n_agents):  # the DDQN's agent 0 is its most significant digit
            move = LATTICE_DIGIT_NAMES[(n // 5**j) % 5]
            ddqn = ddqn * 5 + MOVE_NAMES.index(move)
        order.append(ddqn)
    return torch.tensor(order)


@dataclass(frozen=True)
class DDQNConfig:
    """Hyper-parameters. Defaults: the authors' action set and horizon, a budget that trains
    in minutes on one core."""

    transitions: int = 300_000  # environment transitions (all E environments together)
    envs: int = 32
    hidden: tuple[int, ...] = (128, 128)
    gamma: float = 0.99
    lr: float = 1e-3
    batch: int = 256
    buffer: int = 200_000
    learning_starts: int = 2_000
    updates_per_step: int = 1  # gradient steps per batched environment step
    target_every: int = 50  # a hard copy every 50 steps: each copy is one Bellman backup of the targets
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.5  # share of the budget over which epsilon decays
    # Training horizon: 50, not the authors' 200. Episodes that complete take 12-31 steps; a
    # 200-step horizon fills the replay buffer with long wandering episodes (early exploration
    # rarely completes), and with the same 300k transitions 50 gave 21.49 and 27.43 against
    # 41.30 and 29.30 (docs/baselines.md, "DDQN").
    max_steps: int = 50
    # 1, not the authors' 20: under the "data" rule an episode that completes pays its flight
    # home as the terminal penalty, so with weight 1 the undiscounted return is -ECT. With 20 a
    # completion far from home (5 steps of flight: a penalty of 100) is worth less than never
    # completing (-1 per step to the horizon, discounted: about -87 at gamma 0.99 over 200
    # steps), so the Q-values put off the last data while the agents are far from home: on
    # paper-5-targets (three destinations far apart) the greedy episode then takes 83 steps
    # against 19 with weight 1, both with 200-step episodes (docs/baselines.md, "DDQN").
    lambda_travel: float = 1.0
    lambda_data: float = 10.0
    seed: int = 0


@dataclass
class TrainLog:
    episodes: int = 0
    returns: list[float] = field(default_factory=list)
    wall_s: float = 0.0


def observation_scale(scenario: Scenario) -> tuple[Tensor, Tensor]:
    """(shift, scale) that map positions to about [-1, 1] (the bounds, or the span of every
    start, final and target) and data to [0, 1]: an MLP learns far faster on such inputs."""
    if scenario.bounds is not None:
        (x0, x1), (y0, y1) = scenario.bounds
    else:
        xs = [p[0] for a in scenario.agents for p in (a.start, a.final)] + [t.position[0] for t in scenario.targets]
        ys = [p[1] for a in scenario.agents for p in (a.start, a.final)] + [t.position[1] for t in scenario.targets]
        x0, x1, y0, y1 = min(xs) - 1, max(xs) + 1, min(ys) - 1, max(ys) + 1
    m = scenario.n_agents
    shift = torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2] * m + [0.0] * scenario.n_targets)
    # A zero-width axis (bounds min = max) is constant: any positive divisor keeps it at 0.
    half = [max((x1 - x0) / 2, 1e-3), max((y1 - y0) / 2, 1e-3)]
    scale = torch.tensor(half * m + [max(t.data, 1e-9) for t in scenario.targets])
    return shift, scale


def init_q(dims: list[int], generator: torch.Generator) -> QParams:
    """Linear layers with PyTorch's default uniform(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn
    from `generator` (no global seeding)."""
    params: QParams = {}
    for k, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        bound = 1.0 / math.sqrt(fan_in)
        params[f"q.{k}.weight"] = (torch.rand(fan_out, fan_in, generator=generator) * 2 - 1) * bound
        params[f"q.{k}.bias"] = (torch.rand(fan_out, generator=generator) * 2 - 1) * bound
    return params


def q_values(params: QParams, obs: Tensor) -> Tensor:
    """Q(s, .) for raw observations (B, 2M + T) -> (B, 5^M); ReLU hidden layers."""
    z = ((obs - params["obs_shift"]) / params["obs_scale"]).to(torch.float32)
    layers = sum(1 for name in params if name.endswith(".weight"))
    for k in range(layers):
        z = F.linear(z, params[f"q.{k}.weight"], params[f"q.{k}.bias"])
        if k < layers - 1:
            z = torch.relu(z)
    return z


def train_ddqn(
    scenario: Scenario, cfg: DDQNConfig, progress: Callable[[float, str], None] | None = None
) -> tuple[QParams, TrainLog]:
    """Train a Q-network on `scenario`; returns its tensors (with obs_shift/obs_scale)."""
    say = progress or (lambda fraction, message: None)
    started = time.monotonic()
    gen = torch.Generator().manual_seed(cfg.seed)
    train_scenario = scenario.model_copy(update={"max_steps": cfg.max_steps})
    env = BatchedEnv(train_scenario, cfg.envs, completion_times=False)
    rho_table, alpha_table = joint_moves(scenario.n_agents, scenario.rho_max)
    n_actions, obs_dim = rho_table.shape[0], scenario.obs_dim
    shift, scale = observation_scale(scenario)
    online = init_q([obs_dim, *cfg.hidden, n_actions], gen)
    trainable = list(online.values())
    for p in trainable:
        p.requires_grad_(True)
    online |= {"obs_shift": shift, "obs_scale": scale}
    target = {k: v.detach().clone() for k, v in online.items()}
    optimiser = Adam(trainable, lr=cfg.lr)
    penalty = PenaltyConfig("lagrangian", cfg.lambda_travel, cfg.lambda_data)

    size = min(cfg.buffer, cfg.transitions)
    buf_obs = torch.zeros(size, obs_dim, dtype=torch.float64)
    buf_next = torch.zeros(size, obs_dim, dtype=torch.float64)
    buf_act = torch.zeros(size, dtype=torch.int64)
    buf_rew = torch.zeros(size, dtype=torch.float32)
    buf_end = torch.zeros(size, dtype=torch.float32)
    stored = cursor = updates = 0
    log = TrainLog()
    running = torch.zeros(cfg.envs, dtype=torch.float64)
    chosen = torch.zeros(cfg.envs, dtype=torch.int64)
    total_steps = max(1, cfg.transitions // cfg.envs)

    def act(obs: Tensor, rows: Tensor, n: int) -> tuple[Tensor, Tensor]:
        eps = max(
            cfg.eps_end, cfg.eps_start - (cfg.eps_start - cfg.eps_end) * n / max(1.0, cfg.eps_fraction * total_steps)
        )
        with torch.no_grad():
            greedy = q_values(online, obs).argmax(dim=1)
        explore = torch.rand(obs.shape[0], generator=gen) < eps
        random = torch.randint(0, n_actions, (obs.shape[0],), generator=gen)
        chosen.copy_(torch.where(explore, random, greedy))
        return rho_table[chosen], alpha_table[chosen]

    st = env.tensors
    for tr in run_autoreset(env, act, env.initial_state(), total_steps):
        res = tr.result
        ended = res.terminated | res.truncated
        after = res.state
        travel = torch.linalg.vector_norm(after.positions - st.finals, dim=-1).amax(dim=-1) / env.rho_max
        left = torch.linalg.vector_norm((st.data - after.collected).clamp_min(0.0), dim=-1)
        reward = step_rewards(penalty, res.moved, ended, res.terminated, travel, left)
        idx = (torch.arange(cfg.envs) + cursor) % size
        buf_obs[idx], buf_next[idx], buf_act[idx] = tr.obs, env.observe(after), chosen
        buf_rew[idx], buf_end[idx] = reward.float(), ended.float()
        cursor, stored = (cursor + cfg.envs) % size, min(size, stored + cfg.envs)
        running += reward
        if bool(ended.any()):
            log.returns.extend(running[ended].tolist())
            log.episodes += int(ended.sum())
            running[ended] = 0.0
        if stored >= min(cfg.learning_starts, size):
            for _ in range(cfg.updates_per_step):
                pick = torch.randint(0, stored, (cfg.batch,), generator=gen)
                with torch.no_grad():
                    best_next = q_values(online, buf_next[pick]).argmax(dim=1, keepdim=True)
                    value_next = q_values(target, buf_next[pick]).gather(1, best_next).squeeze(1)
                    y = buf_rew[pick] + cfg.gamma * (1.0 - buf_end[pick]) * value_next
                q = q_values(online, buf_obs[pick]).gather(1, buf_act[pick, None]).squeeze(1)
                F.smooth_l1_loss(q, y).backward()
                optimiser.step()
                updates += 1
                if updates % cfg.target_every == 0:
                    target = {k: v.detach().clone() for k, v in online.items()}
        if tr.step % 500 == 0:
            recent = log.returns[-50:]
            mean = sum(recent) / len(recent) if recent else math.nan
            say(
                tr.step / total_steps,
                f"ddqn: {tr.step * cfg.envs} transitions, {log.episodes} episodes, mean return (last 50) {mean:.2f}",
            )
    log.wall_s = time.monotonic() - started
    return {k: v.detach() for k, v in online.items()}, log


def greedy_actions(scenario: Scenario, params: QParams) -> list[list[tuple[float, float]]]:
    """The greedy policy's actions on the scenario (one episode, its own max_steps)."""
    env = BatchedEnv(scenario, 1, completion_times=False)
    rho_table, alpha_table = joint_moves(scenario.n_agents, scenario.rho_max)
    taken: list[list[tuple[float, float]]] = []

    def act(obs: Tensor, rows: Tensor, n: int) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            a = q_values(params, obs).argmax(dim=1)
        taken.append([(float(r), float(al)) for r, al in zip(rho_table[a[0]], alpha_table[a[0]], strict=True)])
        return rho_table[a], alpha_table[a]

    play(env, act)
    return taken


def q_bundle(params: QParams, scenario: Scenario, cfg: DDQNConfig) -> tuple[PolicyBundle, bytes]:
    """The Q-network as a float32 lattice bundle (SPEC §5), its training configuration in the
    metadata."""
    layers = sum(1 for name in params if name.startswith("q.") and name.endswith(".weight"))
    hidden = [params[f"q.{k}.weight"].shape[0] for k in range(layers - 1)]
    manifest = PolicyManifest(
        format_version=1,
        n_agents=scenario.n_agents,
        n_targets=scenario.n_targets,
        hidden=hidden,
        activation="relu",
        action_head="lattice",
    )
    tensors = {name.replace("q.", "actor.", 1): value for name, value in params.items() if name.startswith("q.")}
    last = layers - 1
    order = bundle_order(scenario.n_agents)
    tensors[f"actor.{last}.weight"] = tensors[f"actor.{last}.weight"][order]
    tensors[f"actor.{last}.bias"] = tensors[f"actor.{last}.bias"][order]
    tensors |= {"obs_shift": params["obs_shift"], "obs_scale": params["obs_scale"]}
    info = {"kind": "ddqn", "rho_max": scenario.rho_max, "config": asdict(cfg)}
    data = encode_bundle(manifest, tensors, dtype=torch.float32, metadata={MANIFEST_KEY: json.dumps(info)})
    return read_bundle(data, max_bytes=max(len(data), 1)), data


def save_q(path: str | Path, params: QParams, scenario: Scenario, cfg: DDQNConfig) -> None:
    """Write `q_bundle` to path."""
    Path(path).write_bytes(q_bundle(params, scenario, cfg)[1])


def load_q(path: str | Path) -> tuple[QParams, PolicyManifest]:
    """A lattice bundle's network as Q-parameters (any lattice bundle with ReLU: the DDQN's, an
    imported one); read through the bundle validator, so nothing is ever unpickled."""
    bundle = load_bundle(path)
    if bundle.manifest.action_head != "lattice" or bundle.manifest.activation != "relu":
        raise HarvestError(
            f"{path}: a DDQN network is a lattice bundle with ReLU; this one has action_head "
            f"{bundle.manifest.action_head!r} and activation {bundle.manifest.activation!r}"
        )
    t = bundle.tensors
    params = {name.replace("actor.", "q.", 1): t[name].to(torch.float32) for name in t if name.startswith("actor.")}
    last = len(bundle.manifest.hidden)
    inverse = torch.argsort(bundle_order(bundle.manifest.n_agents))  # DDQN index -> lattice index
    params[f"q.{last}.weight"] = params[f"q.{last}.weight"][inverse]
    params[f"q.{last}.bias"] = params[f"q.{last}.bias"][inverse]
    shift, scale = default_identity(bundle.manifest.obs_dim)
    params["obs_shift"] = t.get("obs_shift", shift).double()
    params["obs_scale"] = t.get("obs_scale", scale).double()
    return params, bundle.manifest


def default_identity(obs_dim: int) -> tuple[Tensor, Tensor]:
    """The normalisation of a bundle without obs_shift/obs_scale: none."""
    return torch.zeros(obs_dim, dtype=torch.float64), torch.ones(obs_dim, dtype=torch.float64)
