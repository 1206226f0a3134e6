"""The mutable state of one PPO run (training/ppo.py's loop reads and updates it) and its
checkpoint payload, so that a resumed run continues bit for bit."""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import torch
from torch import Tensor

from harvest_core.attacks.learned import Adversary
from harvest_core.sim.disruption import RowDisruption
from harvest_core.sim.env import BatchedEnv, EnvState
from harvest_core.sim.scenario import Scenario, scenario_sha256
from harvest_core.training.checkpoint import CheckpointError
from harvest_core.training.config import PPOConfig
from harvest_core.training.disrupted import DisruptedTraining
from harvest_core.training.networks import initial_network, nominal_episode
from harvest_core.training.privileged_critic import PrivilegedCritic, feature_count
from harvest_core.training.smoothing import make_adversary

__all__ = ["RunState", "seeded_generators"]


def seeded_generators(seed: int) -> tuple[int, int, torch.Generator]:
    """The one seeding block: seeds of the policy and adversary initialisations, and the
    generator for every sample and shuffle of the run."""
    return seed, seed + 1_000_003, torch.Generator().manual_seed(seed + 2_000_003)


class RunState:
    """Mutable state of one run (networks, optimisers, generator, env state, curve, best
    parameters); `payload`/`restore` make it a checkpoint."""

    def __init__(self, scenario: Scenario, cfg: PPOConfig):
        self.scenario, self.cfg = scenario, cfg
        net_seed, adv_seed, self.gen = seeded_generators(cfg.seed)
        self.net = initial_network(scenario, cfg, seed=net_seed)
        if cfg.log_std_final is not None and self.net.log_std is not None:
            self.net.log_std.requires_grad_(False)  # scheduled, not learned
        self.opt = torch.optim.Adam([p for p in self.net.parameters() if p.requires_grad], lr=cfg.lr, eps=1e-5)
        self.adv: Adversary | None = None  # the `learned` attack's mu_phi, in float32
        self.adv_opt: torch.optim.Optimizer | None = None
        if cfg.smooth is not None:
            g = torch.Generator().manual_seed(adv_seed)
            self.adv = make_adversary(self.net, cfg.smooth.epsilon, cfg.smooth.hidden, g)
            self.adv_opt = torch.optim.Adam(self.adv.parameters(), lr=cfg.smooth.adversary_lr)
        # Completion instants tau_i are not used by rewards or ECT: skip their solve.
        self.env = BatchedEnv(
            scenario.model_copy(update={"max_steps": cfg.train_max_steps}), cfg.num_envs, completion_times=False
        )
        self.state: EnvState = self.env.initial_state()
        self.disrupted: DisruptedTraining | None = None
        if cfg.disrupt is not None:
            _, steps = nominal_episode(scenario, self.net)
            self.disrupted = DisruptedTraining(scenario, cfg.disrupt, cfg.num_envs, cfg.seed, steps)
            self.state = self.disrupted.start(self.env, self.state, self.gen)
        self.critic: PrivilegedCritic | None = None  # training-only, never in the bundle
        self.critic_opt: torch.optim.Optimizer | None = None
        if cfg.disrupt is not None and cfg.disrupt.privileged_critic:
            self.critic = PrivilegedCritic(self.net, feature_count(scenario.n_agents, scenario.n_targets))
            self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, eps=1e-5)
        self.update = 0
        self.env_steps = 0
        self.wall = 0.0
        self.curve: list[dict[str, float]] = []
        self.recent: deque[tuple[float, bool, float]] = deque(maxlen=256)  # ect, done, return
        self.ep_return = torch.zeros(cfg.num_envs, dtype=torch.float64)
        self.best_ect = math.inf
        self.best_params: dict[str, Tensor] | None = None
        self.last_eligible = True  # the last evaluation met DisruptionConfig.best_nominal_max

    def payload(self) -> dict[str, Any]:
        return {
            "scenario_sha256": scenario_sha256(self.scenario),
            "config": self.cfg.to_dict(),
            "net": self.net.state_dict(),
            "opt": self.opt.state_dict(),
            "adv": None if self.adv is None else self.adv.state_dict(),
            "adv_opt": None if self.adv_opt is None else self.adv_opt.state_dict(),
            "rng": self.gen.get_state(),
            # Plain containers only (the checkpoint is read with weights_only).
            "env_state": list(self.state[:-1]),
            "env_disruption": None if self.state.disruption is None else list(self.state.disruption),
            "ep_return": self.ep_return,
            "update": self.update,
            "env_steps": self.env_steps,
            "wall": self.wall,
            "curve": self.curve,
            "recent": list(self.recent),
            "best_ect": self.best_ect,
            "best_params": self.best_params,
            "disrupted": None if self.disrupted is None else self.disrupted.payload(),
            "critic": None if self.critic is None else self.critic.state_dict(),
            "critic_opt": None if self.critic_opt is None else self.critic_opt.state_dict(),
        }

    def restore(self, p: dict[str, Any]) -> None:
        if p["scenario_sha256"] != scenario_sha256(self.scenario):
            raise CheckpointError("checkpoint was made for a different scenario")
        self.net.load_state_dict(p["net"])
        self.opt.load_state_dict(p["opt"])
        if (self.adv is None) != (p["adv"] is None):
            raise CheckpointError("checkpoint and config disagree about --smooth")
        if self.adv is not None and self.adv_opt is not None:
            self.adv.load_state_dict(p["adv"])
            self.adv_opt.load_state_dict(p["adv_opt"])
        self.gen.set_state(p["rng"])
        saved = p.get("env_disruption")
        self.state = EnvState(
            *p["env_state"][: len(EnvState._fields) - 1], None if saved is None else RowDisruption(*saved)
        )
        self.ep_return = p["ep_return"]
        self.update, self.env_steps, self.wall = p["update"], p["env_steps"], p["wall"]
        self.curve, self.recent = p["curve"], deque((tuple(r) for r in p["recent"]), maxlen=256)
        self.best_ect, self.best_params = p["best_ect"], p["best_params"]
        if (self.disrupted is None) != (p.get("disrupted") is None):
            raise CheckpointError("checkpoint and config disagree about --disrupt")
        if self.disrupted is not None:
            self.disrupted.restore(p["disrupted"])
        if (self.critic is None) != (p.get("critic") is None):
            raise CheckpointError("checkpoint and config disagree about --disrupt-privileged-critic")
        if self.critic is not None and self.critic_opt is not None:
            self.critic.load_state_dict(p["critic"])
            self.critic_opt.load_state_dict(p["critic_opt"])
