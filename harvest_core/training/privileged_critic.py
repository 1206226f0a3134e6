"""The privileged critic of a disrupted run (`--disrupt-privileged-critic`): V(x, z), the value
of the true observation x together with what the row's disruption hides from the policy, z.

Why: under a mixture of worlds the same observation has very different values (a row whose
slowest target needs 10 % more data takes twice as long), so a critic of x alone averages
over the worlds and its advantages carry that spread as noise. A critic that reads the
world, the failing agent and the row's noise levels (an asymmetric actor-critic, Pinto et al.
2018; OpenAI 2019's privileged value function) removes it. The actor never sees z: it is
training-only, kept in the checkpoint, never written to the bundle. It starts as the network's
own critic (the new input columns at zero), so a fine-tune starts from the bundle's values.

The features z of a row, F = 3T + 2M + 5 (`hidden_features`):
- the world: (factor - 1) / 0.1 of each target's k, bandwidth and data (3T);
- the failing agent, one-hot (M), and whether each agent executes the next step (M);
- the steps until the failing agent stops, / 10 (0 once stopped, and on rows without one);
- delay (steps), dropout, action noise x 10, observation noise x 10.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from harvest_core.policies.network import PolicyNetwork
from harvest_core.training.disruption_mixture import RowDisruptions

__all__ = ["PrivilegedCritic", "feature_count", "hidden_features"]

# Scales that bring the features to about [-2, 2] at the epsilons training uses.
FACTOR_SCALE, STEPS_SCALE, NOISE_SCALE = 0.1, 10.0, 10.0


def feature_count(n_agents: int, n_targets: int) -> int:
    """F, the width of `hidden_features`'s output.

    >>> feature_count(3, 4)
    23
    """
    return 3 * n_targets + 2 * n_agents + 5


def hidden_features(rows: RowDisruptions, steps: Tensor, n_agents: int) -> Tensor:
    """What the disruption of each row hides from the policy, after `steps` executed steps.

    Args:
        rows: the E rows' disruptions (training/disruption_mixture.py).
        steps: (E,) int64, the steps each row has executed (the agents that execute step
            steps + 1 are the running ones, SPEC §6b).
        n_agents: M.

    Returns:
        (E, F) float32, F = feature_count(M, T) (module docstring).

    Example:
        >>> from harvest_core.training.disruption_mixture import undisrupted
        >>> z = hidden_features(undisrupted(2, 3, 4), torch.zeros(2, dtype=torch.int64), 3)
        >>> z.shape, float(z[:, :12].abs().sum()), z[0, 15:18].tolist()
        (torch.Size([2, 23]), 0.0, [1.0, 1.0, 1.0])
    """
    e = int(steps.shape[0])
    world = ((rows.factors - 1) / FACTOR_SCALE).reshape(e, -1)
    agents = torch.arange(n_agents)
    failing = rows.failure_agent[:, None] == agents  # (E, M)
    stopped = failing & (steps + 1 >= rows.failure_step)[:, None]
    has_failure = rows.failure_agent >= 0
    until = torch.where(has_failure, (rows.failure_step - (steps + 1)).clamp(min=0), 0) / STEPS_SCALE
    noise = torch.stack(
        [rows.delay.to(torch.float64), rows.dropout, rows.action_noise * NOISE_SCALE, rows.obs_noise * NOISE_SCALE],
        dim=1,
    )
    parts = [world, failing.to(torch.float64), (~stopped).to(torch.float64), until[:, None].to(torch.float64), noise]
    return torch.cat(parts, dim=1).to(torch.float32)


class PrivilegedCritic(nn.Module):
    """V(x, z): an MLP on the normalised observation and the features, the network's critic's
    shape with F more inputs. x (..., 2M + T) raw, z (..., F) -> (...,)"""

    def __init__(self, net: PolicyNetwork, n_features: int):
        super().__init__()
        if net.critic is None:
            raise ValueError("the network has no critic to start the privileged critic from")
        self.activation = net.activation
        self.layers = nn.ModuleList()
        for index, layer in enumerate(net.critic):
            extra = n_features if index == 0 else 0
            copy = nn.Linear(layer.in_features + extra, layer.out_features, dtype=layer.weight.dtype)
            with torch.no_grad():
                copy.weight.zero_()
                copy.weight[:, : layer.in_features] = layer.weight
                copy.bias.copy_(layer.bias)
            self.layers.append(copy)
        self.register_buffer("obs_shift", net.obs_shift.detach().clone())
        self.register_buffer("obs_scale", net.obs_scale.detach().clone())

    def forward(self, obs: Tensor, features: Tensor) -> Tensor:
        x = (obs.to(self.obs_shift.dtype) - self.obs_shift) / self.obs_scale
        h = torch.cat([x, features.to(x.dtype)], dim=-1)
        last = len(self.layers) - 1
        for k in range(last):
            h = self.activation(self.layers[k](h))
        return self.layers[last](h).squeeze(-1)
