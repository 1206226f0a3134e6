"""Helpers of the attack tests (`from tests.attacks.attack_helpers import ...`)."""

from __future__ import annotations

import torch

from harvest_core.policies.network import PolicyNetwork, init_network
from harvest_core.sim.scenario import Scenario

# Small settings so the learned attack trains in a fraction of a second in tests.
FAST_LEARNED = {"iterations": 2, "rollout_episodes": 4, "grad_steps": 10, "batch_size": 64, "hidden": [16]}


def moving_network(scenario: Scenario, seed: int = 0, **kwargs: object) -> PolicyNetwork:
    """A fresh network whose agents move (rho = 0.8 before the small random part)."""
    net = init_network(scenario, seed=seed, **kwargs)  # type: ignore[arg-type]
    with torch.no_grad():
        net.actor[-1].bias[0::2] = 0.8
    return net


def short(scenario: Scenario, max_steps: int) -> Scenario:
    """The same scenario with fewer steps (keeps tests fast)."""
    return Scenario.model_validate({**scenario.model_dump(), "max_steps": max_steps})
