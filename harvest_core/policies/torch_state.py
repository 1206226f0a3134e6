"""Reading `torch.save` files of tensors safely (`torch.load(weights_only=True)`: tensors and
plain containers only, so no code from the file runs) and finding the Linear layers in them."""

from __future__ import annotations

import io
import lzma
import pickle
import re
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

from harvest_core.errors import BundleError

_TORCH_PICKLE_PROTOCOL = 2  # what torch.save writes, and all its weights_only loader reads
# What reading a damaged zip (member) raises: a bad CRC, a truncated or garbled stream.
ZIP_CORRUPT = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, OSError, ValueError)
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
        except (zipfile.BadZipFile, *ZIP_CORRUPT):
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
