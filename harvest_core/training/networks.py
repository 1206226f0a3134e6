"""The trainer's networks: a fresh actor-critic with the config's log std and rho bias, the
starting network of a run (fresh or a bundle's, for fine-tuning), and the deterministic
nominal episode the run evaluates them on."""

from __future__ import annotations

import torch
from torch import Tensor

from harvest_core.errors import HarvestError
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import PolicyNetwork, init_network, polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import Scenario
from harvest_core.training.config import PPOConfig

__all__ = ["initial_network", "make_network", "nominal_ect", "nominal_episode"]


def make_network(scenario: Scenario, cfg: PPOConfig, seed: int | None = None) -> PolicyNetwork:
    """A fresh float32 actor-critic with the config's log std and rho bias (seed: cfg.seed)."""
    net = init_network(
        scenario,
        hidden=cfg.hidden,
        activation=cfg.activation,
        action_head=cfg.action_head,
        seed=cfg.seed if seed is None else seed,
        critic_hidden=cfg.critic_hidden,
        with_log_std=True,
    )
    net = net.to(torch.float32)  # float32 nets are ~2x faster on CPU; the env stays float64
    with torch.no_grad():
        assert net.log_std is not None
        net.log_std.fill_(cfg.init_log_std)
        if cfg.action_head == "polar_clip":
            net.log_std[0::2] += cfg.rho_log_std_offset
        if cfg.action_head == "polar_clip":
            net.actor[-1].bias[0::2] = cfg.init_rho_bias
    return net


def initial_network(scenario: Scenario, cfg: PPOConfig, seed: int) -> PolicyNetwork:
    """The run's starting network: fresh (make_network), or cfg.init_from's weights (actor,
    critic, normalisation) in float32, with the config's initial log std.

    Raises:
        HarvestError: the bundle cannot be read, is for another scenario shape, or its
            architecture (hidden, activation, head, critic) differs from the config's."""
    net = make_network(scenario, cfg, seed=seed)
    if cfg.init_from is None:
        return net
    bundle = load_bundle(cfg.init_from)
    bundle.check_scenario(scenario)
    start = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)
    theirs = (list(bundle.manifest.hidden), bundle.manifest.activation, bundle.manifest.action_head)
    ours = (list(cfg.hidden), cfg.activation, cfg.action_head)
    if (
        theirs != ours
        or start.critic is None
        or [layer.out_features for layer in start.critic[:-1]] != list(cfg.critic_hidden)
    ):
        raise HarvestError(
            f"--init-from {cfg.init_from!r}: its network (hidden, activation, head {theirs}, critic "
            f"{'none' if start.critic is None else [layer.out_features for layer in start.critic[:-1]]}) is not the "
            f"config's ({ours}, critic {list(cfg.critic_hidden)})"
        )
    with torch.no_grad():
        state = {k: v for k, v in start.state_dict().items() if k != "log_std"}
        net.load_state_dict(state, strict=False)
    return net


@torch.no_grad()
def nominal_episode(scenario: Scenario, net: PolicyNetwork) -> tuple[float, int]:
    """ECT and steps N of one episode with the mean action on the exact simulator (SPEC §4-5)."""
    env = BatchedEnv(scenario, 1)
    head = net.manifest.action_head

    def act(obs: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        return polar_action(net.mean_output(obs), head, env.rho_max)

    state = play(env, act)
    return float(env.outcome(state).ect[0]), int(state.steps[0])


def nominal_ect(scenario: Scenario, net: PolicyNetwork) -> float:
    """ECT of one episode with the mean action on the exact simulator (SPEC §4-5)."""
    return nominal_episode(scenario, net)[0]
