import pytest

from harvest_core.sim.scenario import parse_scenario
from harvest_core.training.ppo import PPOConfig


@pytest.fixture
def tiny_scenario():
    """One agent, one target, the destination to the north while a fresh policy heads east."""
    return parse_scenario(
        {
            "name": "tiny",
            "targets": [{"position": [1.0, 1.0], "data": 1.0, "bandwidth": 2.0, "k": 0.7}],
            "agents": [{"start": [0.0, 0.0], "final": [0.0, 2.5]}],
            "height": 0.5,
            "rho_max": 1.0,
            "max_steps": 12,
            "arrive_tol": 0.05,
            "bounds": [[0.0, 3.0], [0.0, 3.0]],
        }
    )


@pytest.fixture
def tiny_config():
    return PPOConfig(
        total_steps=16 * 16 * 8,
        seed=3,
        num_envs=16,
        rollout_steps=16,
        train_max_steps=8,
        update_epochs=2,
        num_minibatches=2,
        hidden=(16, 16),
        critic_hidden=(16, 16),
        eval_every=4,
        log_every=1000,
        checkpoint_every=1000,
        log_std_final=None,
    )
