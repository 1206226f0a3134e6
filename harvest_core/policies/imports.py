"""Convert an MLP actor trained elsewhere into a SPEC §5 bundle, on the user's own machine.

Sources:
- `sb3`: a Stable-Baselines3 PPO/A2C `model.zip` (MlpPolicy). Only two members are read: the
  `data` JSON (for the activation; its pickled `:serialized:` blobs are never decoded) and
  `policy.pth`, a state_dict of tensors.
- `sb3-dqn`: a Stable-Baselines3 DQN `model.zip` (MlpPolicy), read the same way; its online
  Q-network `q_net.q_net.*` becomes a `lattice` bundle (trained on the env's
  `actions="lattice"` variant, action n is the lattice head's joint move n).
- `cleanrl`: the `agent.pt`/`.cleanrl_model` of CleanRL's ppo_continuous_action.py, i.e.
  `torch.save(agent.state_dict())` with `actor_mean.{0,2,4}`, `actor_logstd`, `critic.*`.
- `state_dict`: any `torch.save(module.state_dict())` of an `nn.Sequential` of Linear layers and
  one elementwise activation (names `PREFIX{k}.weight`/`.bias`); the chain is found by shape.

Every tensor file goes through `torch.load(weights_only=True)`, which only rebuilds tensors and
plain containers and refuses any other object, so importing cannot run code from the file. The
service never imports: it keeps accepting safetensors bundles only (SPEC §5).

The action must be what `harvest/DataHarvesting-v0` takes: (rho_j, alpha_j) per agent,
flattened, the actor's mean output used as is (`polar_clip`: rho clipped to [0, rho_max]).
SB3 clips alpha to the env's [-pi, pi] as well, a bundle does not (SPEC §3: any real), so the
two agree wherever the mean alpha is inside [-pi, pi]; CleanRL's ClipAction wrapper alike.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor

from harvest_core.errors import BundleError
from harvest_core.policies.bundle import LATTICE_MOVES, PolicyBundle, PolicyManifest, encode_bundle, read_bundle
from harvest_core.policies.sb3_zip import from_sb3, from_sb3_dqn
from harvest_core.policies.torch_state import Layers, linear_chain, load_tensors
from harvest_core.sim.scenario import Scenario

Source = Literal["sb3", "sb3-dqn", "cleanrl", "state_dict"]
SOURCES: tuple[str, ...] = ("sb3", "sb3-dqn", "cleanrl", "state_dict")


def _from_cleanrl(path: Path, data: bytes) -> tuple[Layers, Layers, Tensor | None]:
    tensors = load_tensors(data, repr(str(path)))
    actor = linear_chain(tensors, "actor_mean.")
    if not actor:
        raise BundleError(
            f"{str(path)!r} has no actor_mean.K.weight tensors: not a CleanRL ppo_continuous_action agent "
            "(try --from state_dict --prefix)"
        )
    log_std = tensors.get("actor_logstd")
    return actor, linear_chain(tensors, "critic."), None if log_std is None else log_std.reshape(-1)


def _from_state_dict(
    path: Path, data: bytes, prefix: str | None, action_dim: int | None
) -> tuple[Layers, Layers, Tensor | None, dict[str, Tensor]]:
    """Also returns obs_shift/obs_scale when present (a harvest PolicyNetwork's own state_dict)."""
    tensors = load_tensors(data, repr(str(path)))
    if prefix is None:
        prefixes = sorted({m.group(1) for n in tensors if (m := re.match(r"(.*?)\d+\.weight$", n))})
        # A SPEC §5 name set is unambiguous; otherwise the one chain whose output is an action.
        chains = {p: linear_chain(tensors, p) for p in prefixes}
        fits = [
            p
            for p, c in chains.items()
            if c and (c[-1][0].shape[0] == action_dim if action_dim else c[-1][0].shape[0] % 2 == 0)
        ]
        if "actor." in fits:
            fits = ["actor."]
        if len(fits) != 1:
            raise BundleError(
                "cannot tell which layers are the actor (candidates: "
                f"{', '.join(repr(p) for p in fits) or 'none'}): give --prefix"
            )
        prefix = fits[0]
    actor = linear_chain(tensors, prefix)
    if not actor:
        raise BundleError(f"no tensors named {prefix}K.weight in {str(path)!r}")
    log_std = tensors.get("log_std")
    critic = linear_chain(tensors, "critic.") if prefix == "actor." else []
    return actor, critic, log_std, {k: tensors[k] for k in ("obs_shift", "obs_scale") if k in tensors}


def network_sizes(in_dim: int, out_dim: int, action_head: str, scenario: Scenario | None) -> tuple[int, int]:
    """(M, T) of a network mapping in_dim observations to out_dim outputs under the head (2M
    outputs, or 5^M for `lattice`; 2M + T inputs), checked against `scenario` when given."""
    if action_head == "lattice":
        n_agents = next((m for m in range(1, 32) if LATTICE_MOVES**m >= out_dim), 0)
        if LATTICE_MOVES**n_agents != out_dim:
            raise BundleError(
                f"the network maps {in_dim} inputs to {out_dim} outputs: the lattice head needs 5^M outputs "
                "(5, 25, 125, ...), one per joint move"
            )
    elif out_dim % 2 == 0:
        n_agents = out_dim // 2
    else:
        raise BundleError(
            f"the actor maps {in_dim} inputs to {out_dim} outputs: a harvest actor maps 2M + T observations "
            "to 2M outputs (rho, alpha per agent)"
        )
    n_targets = in_dim - 2 * n_agents
    if n_targets < 1:
        raise BundleError(
            f"the network maps {in_dim} inputs to {out_dim} outputs: too few inputs for {n_agents} agents' positions "
            "(2M) and at least one target"
        )
    if scenario is not None and (scenario.n_agents, scenario.n_targets) != (n_agents, n_targets):
        width = LATTICE_MOVES**scenario.n_agents if action_head == "lattice" else 2 * scenario.n_agents
        raise BundleError(
            f"the network is for {n_agents} agents and {n_targets} targets ({in_dim} inputs, {out_dim} outputs), "
            f"scenario {scenario.name!r} has {scenario.n_agents} and {scenario.n_targets} ({scenario.obs_dim} inputs, "
            f"{width} outputs with action_head {action_head!r})"
        )
    return n_agents, n_targets


def import_policy(
    path: str | Path,
    source: Source,
    *,
    activation: str | None = None,
    prefix: str | None = None,
    action_head: str | None = None,
    scenario: Scenario | None = None,
) -> tuple[PolicyBundle, bytes]:
    """Read `path` as `source`, check the architecture, and encode a validated SPEC §5 bundle
    (float32). n_agents M = outputs / 2 and n_targets T = inputs - 2M, checked against
    `scenario` when given. activation: for sb3 read from the zip; otherwise default tanh.
    action_head: default `lattice` for sb3-dqn, `polar_clip` otherwise."""
    action_head = action_head or ("lattice" if source == "sb3-dqn" else "polar_clip")
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BundleError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    normalization: dict[str, Tensor] = {}
    critic: Layers = []
    log_std: Tensor | None = None
    if source == "sb3-dqn":
        if action_head != "lattice":
            raise BundleError(f"an SB3 DQN's Q-values take the lattice head; --action-head {action_head} cannot")
        actor, found = from_sb3_dqn(path, data)
        if activation is not None and activation != found:
            raise BundleError(f"--activation {activation} disagrees with the SB3 model's {found}")
        activation = found
    elif source == "sb3":
        actor, critic, log_std, found = from_sb3(path, data)
        if activation is not None and activation != found:
            raise BundleError(f"--activation {activation} disagrees with the SB3 model's {found}")
        activation = found
    elif source == "cleanrl":
        actor, critic, log_std = _from_cleanrl(path, data)
    elif source == "state_dict":
        actor, critic, log_std, normalization = _from_state_dict(
            path,
            data,
            prefix,
            None
            if scenario is None
            else (LATTICE_MOVES**scenario.n_agents if action_head == "lattice" else 2 * scenario.n_agents),
        )
    else:
        raise BundleError(f"unknown source {source!r}; known: {', '.join(SOURCES)}")
    activation = activation or "tanh"
    in_dim, out_dim = actor[0][0].shape[1], actor[-1][0].shape[0]
    n_agents, n_targets = network_sizes(in_dim, out_dim, action_head, scenario)
    tensors = {}
    for k, (w, b) in enumerate(actor):
        tensors[f"actor.{k}.weight"], tensors[f"actor.{k}.bias"] = w, b
    # The critic and log_std are optional in a bundle: keep them only when they fit exactly.
    if critic and critic[0][0].shape[1] == in_dim and critic[-1][0].shape[0] == 1:
        for k, (w, b) in enumerate(critic):
            tensors[f"critic.{k}.weight"], tensors[f"critic.{k}.bias"] = w, b
    if log_std is not None and log_std.shape == (out_dim,) and action_head != "lattice":
        tensors["log_std"] = log_std
    for name, value in normalization.items():
        if value.shape != (in_dim,):
            raise BundleError(f"{name} has shape {list(value.shape)}, the actor takes {in_dim} inputs")
        tensors[name] = value
    try:
        manifest = PolicyManifest(
            format_version=1,
            n_agents=n_agents,
            n_targets=n_targets,
            hidden=[w.shape[0] for w, _ in actor[:-1]],
            activation=activation,
            action_head=action_head,
        )  # type: ignore[arg-type]
    except ValueError as exc:
        raise BundleError(
            f"cannot express this actor as a SPEC §5 bundle: {' '.join(str(exc).split())[:200]}"
        ) from None
    origin = {"from": source, "file": path.name, "file_sha256": hashlib.sha256(data).hexdigest()}
    encoded = encode_bundle(
        manifest, tensors, dtype=torch.float32, metadata={"harvest.import": json.dumps(origin, sort_keys=True)}
    )
    return read_bundle(encoded, max_bytes=max(len(encoded), 1)), encoded
