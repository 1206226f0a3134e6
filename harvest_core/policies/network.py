"""The policy network of a bundle (SPEC §5): an MLP with a mean output, its action heads
(polar_clip, unit_squash, lattice), and a way to create a fresh, valid bundle.

`PolicyNetwork` is an ordinary torch module, so the evaluator runs it, the attacks
differentiate through it, and the trainer optimises it; `to_bundle` writes it back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from harvest_core.policies.bundle import LATTICE_MOVES, PolicyBundle, PolicyManifest, encode_bundle, read_bundle
from harvest_core.sim.scenario import Scenario

# In place, on the fresh output of the layer before: autograd allows it (a linear layer's backward
# needs its input, not its output), and a forward pass over thousands of rows saves a buffer per
# layer (6 % of the pass: docs/benchmarks.md).
_ACTIVATIONS = {"tanh": torch.tanh_, "relu": torch.relu_}


def _mlp(dims: Sequence[int], dtype: torch.dtype) -> nn.ModuleList:
    return nn.ModuleList(nn.Linear(a, b, dtype=dtype) for a, b in zip(dims[:-1], dims[1:], strict=True))


class PolicyNetwork(nn.Module):
    """Actor MLP (and optional critic) of one bundle; all inputs are raw observations x."""

    def __init__(
        self,
        manifest: PolicyManifest,
        *,
        critic_hidden: Sequence[int] | None = None,
        with_log_std: bool = False,
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
        self.manifest = manifest
        self.activation = _ACTIVATIONS[manifest.activation]
        obs_dim, act_dim = manifest.obs_dim, manifest.action_dim
        self.actor = _mlp([obs_dim, *manifest.hidden, manifest.output_dim], dtype)
        self.critic = None if critic_hidden is None else _mlp([obs_dim, *critic_hidden, 1], dtype)
        self.log_std = nn.Parameter(torch.zeros(act_dim, dtype=dtype)) if with_log_std else None
        self.register_buffer("obs_shift", torch.zeros(obs_dim, dtype=dtype))
        self.register_buffer("obs_scale", torch.ones(obs_dim, dtype=dtype))

    def _run(self, layers: nn.ModuleList, obs: Tensor) -> Tensor:
        h = (obs.to(self.obs_shift.dtype) - self.obs_shift).div_(self.obs_scale)
        # By index, not layers[:-1]: slicing a ModuleList builds a new module on every call
        # (tens of microseconds, most of a forward pass on a few rows).
        last = len(layers) - 1
        for k in range(last):
            h = self.activation(layers[k](h))
        return layers[last](h)

    def mean_output(self, obs: Tensor) -> Tensor:
        """o = W_L h_L + b_L.  obs (..., 2M + T) -> (..., 2M), or (..., 5^M) for `lattice`"""
        return self._run(self.actor, obs)

    def value(self, obs: Tensor) -> Tensor:
        """Critic's estimate.  obs (..., 2M + T) -> (...,)"""
        if self.critic is None:
            raise ValueError("this policy has no critic")
        return self._run(self.critic, obs).squeeze(-1)

    @classmethod
    def from_bundle(cls, bundle: PolicyBundle, dtype: torch.dtype = torch.float64) -> PolicyNetwork:
        t = bundle.tensors
        depth = sum(1 for n in t if n.startswith("critic.") and n.endswith(".weight"))
        critic_hidden = [t[f"critic.{k}.weight"].shape[0] for k in range(depth - 1)] if depth else None
        net = cls(bundle.manifest, critic_hidden=critic_hidden, with_log_std="log_std" in t, dtype=dtype)
        # SPEC §5 tensor names are exactly this module's state_dict keys.
        net.load_state_dict({name: value.to(dtype) for name, value in t.items()}, strict=False)
        return net

    def bundle_tensors(self) -> dict[str, Tensor]:
        """Tensors under their SPEC §5 names."""
        return {name: value.detach() for name, value in self.state_dict().items()}

    def to_bundle(
        self, *, dtype: torch.dtype = torch.float32, metadata: dict[str, str] | None = None
    ) -> tuple[PolicyBundle, bytes]:
        """Encode as a safetensors file, read back through the validator (so it is valid)."""
        data = encode_bundle(self.manifest, self.bundle_tensors(), dtype=dtype, metadata=metadata)
        return read_bundle(data, max_bytes=max(len(data), 1)), data


# SPEC §5 lattice digits 0..4: north, south, east, west, hover, as (rho / rho_max, alpha).
LATTICE_DIGITS: tuple[tuple[float, float], ...] = (
    (1.0, math.pi / 2),
    (1.0, -math.pi / 2),
    (1.0, 0.0),
    (1.0, math.pi),
    (0.0, 0.0),
)
LATTICE_DIGIT_NAMES = ("north", "south", "east", "west", "hover")
_LATTICE_TABLES: dict[tuple[int, torch.dtype, torch.device], tuple[Tensor, Tensor]] = {}


def lattice_moves(
    n_agents: int, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
) -> tuple[Tensor, Tensor]:
    """Every joint move of the lattice head, by its index n: agent j takes digit j of n in base 5
    (agent 0 the least significant), scaled by rho_max = 1.  -> rho, alpha (5^M, M)"""
    key = (n_agents, dtype, torch.device(device))
    if key not in _LATTICE_TABLES:
        n = torch.arange(LATTICE_MOVES**n_agents)
        digits = torch.stack([(n // LATTICE_MOVES**j) % LATTICE_MOVES for j in range(n_agents)], dim=-1)
        table = torch.tensor(LATTICE_DIGITS, dtype=dtype)
        _LATTICE_TABLES[key] = (table[digits, 0].to(device), table[digits, 1].to(device))
    return _LATTICE_TABLES[key]


def lattice_index(output: Tensor) -> Tensor:
    """The chosen joint move: argmax over the 5^M outputs, the lowest index on ties (torch's
    argmax returns the first maximal value).  output (..., 5^M) -> (...,) int64"""
    return output.argmax(dim=-1)


def lattice_action(index: Tensor, n_agents: int, rho_max: float) -> tuple[Tensor, Tensor]:
    """Joint move indices as polar actions, float64 whatever the network's precision (the moves
    are constants, not outputs).  index (...,) -> rho, alpha (..., M)"""
    rho, alpha = lattice_moves(n_agents, torch.float64, index.device)
    return rho_max * rho[index], alpha[index]


def lattice_agents(output: Tensor) -> int:
    """M from a lattice output's width 5^M (checked by the bundle's validation)."""
    return round(math.log(output.shape[-1], LATTICE_MOVES))


def polar_action(output: Tensor, action_head: str, rho_max: float) -> tuple[Tensor, Tensor]:
    """SPEC §5 action heads.  output (..., 2M) (or (..., 5^M) for `lattice`) -> rho, alpha (..., M)"""
    if action_head == "lattice":
        return lattice_action(lattice_index(output), lattice_agents(output), rho_max)
    first, second = output[..., 0::2], output[..., 1::2]
    if action_head == "polar_clip":
        return first.clamp(0.0, rho_max), second
    u_rho, u_alpha = (torch.tanh(first) + 1) / 2, (torch.tanh(second) + 1) / 2
    return rho_max * u_rho, 2 * math.pi * u_alpha


def displacement(output: Tensor, action_head: str, rho_max: float) -> Tensor:
    """Mean displacement rho (cos alpha, sin alpha).  output (..., 2M) -> (..., M, 2)"""
    return polar_displacement(*polar_action(output, action_head, rho_max))


def polar_displacement(rho: Tensor, alpha: Tensor) -> Tensor:
    """rho (cos alpha, sin alpha) of polar actions.  rho, alpha (..., M) -> (..., M, 2)"""
    return torch.stack([rho * torch.cos(alpha), rho * torch.sin(alpha)], dim=-1)


def default_obs_normalization(scenario: Scenario) -> tuple[Tensor, Tensor]:
    """Centre and half-range of each observation: positions over the bounds (or the span of
    starts and finals), collected data over [0, D]. Keeps a fresh network's inputs near [-1, 1]."""
    points = [p for a in scenario.agents for p in (a.start, a.final)]
    if scenario.bounds is not None:
        (x0, x1), (y0, y1) = scenario.bounds
    else:
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        x0, x1, y0, y1 = min(xs) - 1, max(xs) + 1, min(ys) - 1, max(ys) + 1
    shift = [(x0 + x1) / 2, (y0 + y1) / 2] * scenario.n_agents + [t.data / 2 for t in scenario.targets]
    # A zero-width axis (bounds min = max pins that coordinate) has nothing to scale: the floor
    # keeps the divisor valid (the input there is always 0), as for a target without data.
    scale = [max((x1 - x0) / 2, 1e-3), max((y1 - y0) / 2, 1e-3)] * scenario.n_agents + [
        max(t.data / 2, 1e-3) for t in scenario.targets
    ]
    return torch.tensor(shift, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64)


def init_network(
    scenario: Scenario,
    *,
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
    action_head: str = "polar_clip",
    seed: int = 0,
    critic_hidden: Sequence[int] | None = None,
    with_log_std: bool = False,
) -> PolicyNetwork:
    """A randomly initialised network for a scenario: orthogonal weights (gain sqrt 2 for hidden
    layers, 0.01 for the output, as in CleanRL's PPO), zero biases, default normalisation."""
    manifest = PolicyManifest(
        format_version=1,
        n_agents=scenario.n_agents,
        n_targets=scenario.n_targets,
        hidden=list(hidden),
        activation=activation,
        action_head=action_head,
    )
    net = PolicyNetwork(manifest, critic_hidden=critic_hidden, with_log_std=with_log_std)
    generator = torch.Generator().manual_seed(seed)
    for layers, last_gain in ((net.actor, 0.01), (net.critic, 1.0)):
        if layers is None:
            continue
        for i, layer in enumerate(layers):
            gain = last_gain if i == len(layers) - 1 else math.sqrt(2)
            nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
            nn.init.zeros_(layer.bias)
    shift, scale = default_obs_normalization(scenario)
    net.obs_shift.copy_(shift)
    net.obs_scale.copy_(scale)
    return net


def init_bundle(scenario: Scenario, hidden: Sequence[int] = (64, 64), seed: int = 0, **kwargs: object) -> PolicyBundle:
    """A valid, randomly initialised bundle (the format's living example)."""
    bundle, _ = init_network(scenario, hidden=hidden, seed=seed, **kwargs).to_bundle()  # type: ignore[arg-type]
    return bundle
