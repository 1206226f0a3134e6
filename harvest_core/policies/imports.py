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
import io
import json
import lzma
import pickle
import re
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from harvest_core.errors import BundleError
from harvest_core.policies.bundle import LATTICE_MOVES, PolicyBundle, PolicyManifest, encode_bundle, read_bundle
from harvest_core.sim.scenario import Scenario

Source = Literal["sb3", "sb3-dqn", "cleanrl", "state_dict"]
SOURCES: tuple[str, ...] = ("sb3", "sb3-dqn", "cleanrl", "state_dict")
MAX_MEMBER_BYTES = 256 * 2**20  # a zip member is inflated in memory: bound it (zip bombs)
_CHUNK_BYTES = 1 * 2**20
_TORCH_PICKLE_PROTOCOL = 2  # what torch.save writes, and all its weights_only loader reads
# The compressions Python's zipfile inflates; another (Deflate64, PPMd...) is named in the error.
_COMPRESSIONS = {zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA}
# What inflating a damaged member raises: a bad CRC, a truncated or garbled stream.
_CORRUPT = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, OSError, ValueError)
_SB3_ACTIVATIONS = {"Tanh": "tanh", "ReLU": "relu"}
Layers = list[tuple[Tensor, Tensor]]  # (weight [out, in], bias [out]) per Linear layer


def load_tensors(data: bytes, what: str) -> dict[str, Tensor]:
    """torch.load(weights_only=True) of a state_dict; nested dicts are flattened with dots."""
    try:
        # torch warns about some valid files (a protocol-4 pickle...): the caller gets the
        # tensors or one error line, never a warning it cannot act on.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        protocol = _pickle_protocol(data)
        if protocol is not None and protocol > _TORCH_PICKLE_PROTOCOL:
            raise BundleError(
                f"{what} was saved with pickle protocol {protocol}, which the safe loader (torch.load with "
                f"weights_only=True) cannot read: save it again with torch.save's default protocol "
                f"({_TORCH_PICKLE_PROTOCOL})"
            ) from None
        raise BundleError(
            f"{what} holds Python objects other than tensors, which are never unpickled here "
            "(a whole pickled model?); save `model.state_dict()` with torch.save instead "
            f"({' '.join(str(exc).split())[:160]})"
        ) from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise BundleError(
            f"{what} is not a torch.save file: {type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
        ) from None
    if not isinstance(obj, dict):
        raise BundleError(f"{what} holds a {type(obj).__name__}, not a state_dict (a mapping of names to tensors)")
    return dict(_flatten(obj))


def _pickle_protocol(data: bytes) -> int | None:
    """The pickle protocol of a torch.save file (its data.pkl when a zip), or None: a pickle of
    protocol 2 or more starts with PROTO (0x80) and the number."""
    head = data[:2]
    if data[:4] == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as archive:
                name = next((n for n in archive.namelist() if n.endswith("data.pkl")), None)
                head = b"" if name is None else archive.open(name).read(2)
        except (zipfile.BadZipFile, *_CORRUPT):
            return None
    return head[1] if len(head) == 2 and head[0] == 0x80 else None


def _flatten(obj: dict[Any, Any], prefix: str = "") -> Iterator[tuple[str, Tensor]]:
    for key, value in obj.items():
        if isinstance(value, Tensor):
            yield f"{prefix}{key}", value.detach().to(torch.float64)
        elif isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}.")


def linear_chain(tensors: dict[str, Tensor], prefix: str) -> Layers:
    """The Linear layers `PREFIX{k}.weight/bias`, by increasing k, checked to chain.  Anything
    else numbered under the prefix (a LayerNorm's 1-D weight, a conv) cannot be expressed."""
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.(weight|bias)$")
    found: dict[int, dict[str, Tensor]] = {}
    for name, tensor in tensors.items():
        match = pattern.match(name)
        if match:
            found.setdefault(int(match.group(1)), {})[match.group(2)] = tensor
    layers: Layers = []
    for k in sorted(found):
        parts = found[k]
        w, b = parts.get("weight"), parts.get("bias")
        if w is None or b is None or w.dim() != 2 or b.shape != (w.shape[0],):
            shape = None if w is None else list(w.shape)
            raise BundleError(
                f"layer {prefix}{k} is not a Linear layer with a bias (weight shape {shape}): only MLPs of "
                "Linear layers and one activation can be imported"
            )
        if layers and layers[-1][0].shape[0] != w.shape[1]:
            raise BundleError(
                f"layer {prefix}{k} takes {w.shape[1]} inputs but the layer before gives {layers[-1][0].shape[0]}"
            )
        layers.append((w, b))
    return layers


def _read_zip_member(archive: zipfile.ZipFile, name: str, path: Path) -> bytes:
    """The member inflated, at most MAX_MEMBER_BYTES of it whatever the zip declares (a zip bomb
    declares a small size and inflates to gigabytes); BundleError naming the file otherwise."""
    where = f"{name!r} in {str(path)!r}"
    try:
        info = archive.getinfo(name)
    except KeyError:
        raise BundleError(f"{str(path)!r} has no {name!r}: not a Stable-Baselines3 model zip") from None
    if info.flag_bits & 0x1:
        raise BundleError(f"{where} is encrypted: save the model without a password")
    if info.compress_type not in _COMPRESSIONS:
        raise BundleError(
            f"{where} uses zip compression method {info.compress_type} (Deflate64 is 9), which cannot be read: "
            "re-save it with Deflate"
        )
    if info.file_size > MAX_MEMBER_BYTES:
        raise BundleError(f"{where} inflates to {info.file_size} bytes, over {MAX_MEMBER_BYTES}")
    chunks, total = [], 0
    try:
        with archive.open(info) as member:
            while chunk := member.read(_CHUNK_BYTES):
                total += len(chunk)
                if total > MAX_MEMBER_BYTES:
                    raise BundleError(
                        f"{where} inflates to more than {MAX_MEMBER_BYTES} bytes (it declares {info.file_size}): "
                        "not a Stable-Baselines3 model"
                    )
                chunks.append(chunk)
    except (NotImplementedError, RuntimeError) as exc:  # zipfile's "not supported", "encrypted"
        raise BundleError(f"{where} cannot be read: {' '.join(str(exc).split())[:160]}") from None
    except zipfile.BadZipFile as exc:
        if "CRC" not in str(exc):
            raise BundleError(f"{where} is corrupt: {' '.join(str(exc).split())[:160]}") from None
        # zipfile stops at the declared size: a member inflating to more fails its CRC there.
        raise BundleError(
            f"{where} is corrupt: its CRC does not match (damaged, or it inflates to more than the "
            f"{info.file_size} bytes it declares)"
        ) from None
    except _CORRUPT as exc:
        raise BundleError(f"{where} is corrupt: {type(exc).__name__}: {' '.join(str(exc).split())[:160]}") from None
    return b"".join(chunks)


def _read_data_json(archive: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    try:
        data_json = json.loads(_read_zip_member(archive, "data", path))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise BundleError(f"'data' in {str(path)!r} is not JSON: not a Stable-Baselines3 model zip") from None
    except RecursionError:
        raise BundleError(f"'data' in {str(path)!r} is JSON nested too deeply: not a Stable-Baselines3 model") from None
    if not isinstance(data_json, dict):
        raise BundleError(f"'data' in {str(path)!r} is not a JSON object: not a Stable-Baselines3 model zip")
    return data_json


def _sb3_activation(data_json: dict[str, Any], default: str = "Tanh") -> str:
    """From the repr SB3 writes next to its pickled blob ("<class '...activation.ReLU'>");
    absent, the algorithm's default (PPO/A2C: Tanh, DQN: ReLU)."""
    kwargs = data_json.get("policy_kwargs") or {}
    for key in ("features_extractor_class", "squash_output"):
        if kwargs.get(key) not in (None, False) and "FlattenExtractor" not in str(kwargs.get(key)):
            raise BundleError(f"SB3 policy_kwargs {key}={kwargs[key]!r} cannot be expressed as a SPEC §5 MLP bundle")
    if data_json.get("use_sde"):
        raise BundleError("SB3 models trained with use_sde (gSDE) are not supported: train with use_sde=False")
    text = str(kwargs.get("activation_fn", default))
    for name, activation in _SB3_ACTIVATIONS.items():
        if text.endswith(f".{name}'>") or text == name:
            return activation
    raise BundleError(f"SB3 activation {text!r} is not supported (tanh or relu)")


def _sb3_members(path: Path, data: bytes) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """An SB3 zip's `data` JSON and `policy.pth` tensors (nothing else is read)."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError, EOFError):  # ValueError: a central directory that lies
        raise BundleError(
            f"{str(path)!r} is not a zip file: not a Stable-Baselines3 model (use --from cleanrl or "
            "state_dict for torch.save files)"
        ) from None
    with archive:
        data_json = _read_data_json(archive, path)
        tensors = load_tensors(_read_zip_member(archive, "policy.pth", path), f"policy.pth in {str(path)!r}")
    extra = sorted(n for n in tensors if "features_extractor" in n)
    if extra:
        raise BundleError(
            f"the policy has a features extractor with parameters ({extra[0]}, ...): only MLP policies can be imported"
        )
    return data_json, tensors


def _from_sb3_dqn(path: Path, data: bytes) -> tuple[Layers, str]:
    """The online Q-network of an SB3 DQN (q_net.q_net.K; the target copy is left out)."""
    data_json, tensors = _sb3_members(path, data)
    q_net = linear_chain(tensors, "q_net.q_net.")
    if not q_net:
        policy = str((data_json.get("policy_class") or {}).get("__module__", "?"))
        raise BundleError(
            f"no q_net.q_net.K tensors in policy.pth (policy from {policy}): not an SB3 DQN MlpPolicy (PPO/A2C: "
            "--from sb3)"
        )
    return q_net, _sb3_activation(data_json, default="ReLU")


def _from_sb3(path: Path, data: bytes) -> tuple[Layers, Layers, Tensor | None, str]:
    data_json, tensors = _sb3_members(path, data)
    activation = _sb3_activation(data_json)
    if "action_net.weight" not in tensors:
        policy = str((data_json.get("policy_class") or {}).get("__module__", "?"))
        hint = " (a DQN: --from sb3-dqn)" if any(n.startswith("q_net.") for n in tensors) else ""
        raise BundleError(
            f"no action_net in policy.pth (policy from {policy}): only PPO/A2C MlpPolicy actors can be imported{hint}"
        )
    # Old SB3 versions had a shared trunk before the policy/value branches.
    shared = linear_chain(tensors, "mlp_extractor.shared_net.")
    actor = (
        shared
        + linear_chain(tensors, "mlp_extractor.policy_net.")
        + [(tensors["action_net.weight"], tensors["action_net.bias"])]
    )
    critic: Layers = []
    if "value_net.weight" in tensors:
        critic = (
            shared
            + linear_chain(tensors, "mlp_extractor.value_net.")
            + [(tensors["value_net.weight"], tensors["value_net.bias"])]
        )
    return actor, critic, tensors.get("log_std"), activation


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
        actor, found = _from_sb3_dqn(path, data)
        if activation is not None and activation != found:
            raise BundleError(f"--activation {activation} disagrees with the SB3 model's {found}")
        activation = found
    elif source == "sb3":
        actor, critic, log_std, found = _from_sb3(path, data)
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
