"""Stable-Baselines3 model zips (PPO/A2C and DQN MlpPolicy): only the `data` JSON (for the
activation; its pickled `:serialized:` blobs are never decoded) and `policy.pth` are read, each
member inflated up to MAX_MEMBER_BYTES whatever the zip declares."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

from torch import Tensor

from harvest_core.errors import BundleError
from harvest_core.policies.torch_state import ZIP_CORRUPT, Layers, linear_chain, load_tensors

MAX_MEMBER_BYTES = 256 * 2**20  # a zip member is inflated in memory: bound it (zip bombs)
_CHUNK_BYTES = 1 * 2**20
# The compressions Python's zipfile inflates; another (Deflate64, PPMd...) is named in the error.
_COMPRESSIONS = {zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA}
_SB3_ACTIVATIONS = {"Tanh": "tanh", "ReLU": "relu"}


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
    except ZIP_CORRUPT as exc:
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


def from_sb3_dqn(path: Path, data: bytes) -> tuple[Layers, str]:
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


def from_sb3(path: Path, data: bytes) -> tuple[Layers, Layers, Tensor | None, str]:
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
