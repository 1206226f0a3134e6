"""The policy file format (SPEC §5): a safetensors file with a JSON manifest.

Uploaded bytes are parsed here and nowhere else, by hand, so that nothing in them can run:
the 8-byte header length is checked against the file size before the header is read, the
header is plain JSON, and tensors are copied out of the byte buffer with numpy.frombuffer.
No pickle, no torch.load, no TorchScript.

Validation runs on numpy arrays and torch is imported only to hand the tensors over
(`read_bundle`), so `inspect_bundle` (`harvest policy inspect`) starts without torch.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from harvest_core.errors import BundleError, first_error
from harvest_core.sim.scenario import Scenario
from harvest_wire.policy import ACTION_HEADS as ACTION_HEADS
from harvest_wire.policy import LATTICE_MOVES as LATTICE_MOVES
from harvest_wire.policy import MAX_LATTICE_AGENTS as MAX_LATTICE_AGENTS
from harvest_wire.policy import ActionHead as ActionHead
from harvest_wire.policy import PolicyManifest as PolicyManifest
from harvest_wire.scenario import MAX_DATA

if TYPE_CHECKING:
    import torch
    from torch import Tensor

MANIFEST_KEY = "harvest.policy"
DEFAULT_MAX_BYTES = 16 * 2**20
MAX_HEADER_BYTES = 1 * 2**20
MAX_RANK = 4
_DTYPES = {"F32": np.dtype("<f4"), "F64": np.dtype("<f8")}


@dataclass(frozen=True)
class PolicyBundle:
    """A validated policy file: its manifest, its tensors (float64), and the file's sha256."""

    manifest: PolicyManifest
    tensors: dict[str, Tensor]
    sha256: str
    metadata: dict[str, str] = field(default_factory=dict)  # other __metadata__ entries, kept as is
    dtypes: dict[str, str] = field(default_factory=dict)  # name -> "F32" | "F64" as stored

    def check_scenario(self, scenario: Scenario) -> None:
        """The bundle must be made for this scenario's numbers of agents and targets."""
        m = self.manifest
        if (m.n_agents, m.n_targets) != (scenario.n_agents, scenario.n_targets):
            raise BundleError(
                f"policy is for {m.n_agents} agents and {m.n_targets} targets, but scenario "
                f"{scenario.name!r} has {scenario.n_agents} agents and {scenario.n_targets} targets"
            )

    def shapes(self) -> dict[str, list[int]]:
        return {name: list(t.shape) for name, t in sorted(self.tensors.items())}


def expected_shapes(manifest: PolicyManifest) -> dict[str, tuple[int, ...]]:
    """Shapes of the required actor tensors (actor.K.weight/bias), nothing else: the optional
    obs_shift, obs_scale and log_std are sized by OPTIONAL_SHAPES, the critic by _check_critic."""
    dims = [manifest.obs_dim, *manifest.hidden, manifest.output_dim]
    shapes: dict[str, tuple[int, ...]] = {}
    for k in range(len(dims) - 1):
        shapes[f"actor.{k}.weight"] = (dims[k + 1], dims[k])
        shapes[f"actor.{k}.bias"] = (dims[k + 1],)
    return shapes


OPTIONAL_SHAPES = {"obs_shift": "obs", "obs_scale": "obs", "log_std": "action"}


# The checks below run on the numpy arrays read from the file (before torch is involved);
# they use only what numpy arrays and torch tensors share (.shape, .ndim).
def _check_critic(tensors: dict[str, np.ndarray], obs_dim: int) -> None:
    names = sorted(n for n in tensors if n.startswith("critic."))
    if not names:
        return
    depth = len(names) // 2
    expected = {f"critic.{k}.{p}" for k in range(depth) for p in ("weight", "bias")}
    if set(names) != expected or len(names) % 2:
        raise BundleError(f"critic tensors must be critic.0..{depth - 1}.weight/bias, found {names}")
    width = obs_dim
    for k in range(depth):
        w, b = tensors[f"critic.{k}.weight"], tensors[f"critic.{k}.bias"]
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            raise BundleError(
                f"critic.{k}: weight {list(w.shape)} / bias {list(b.shape)} do not chain from input width {width}"
            )
        width = w.shape[0]
    if width != 1:
        raise BundleError(f"critic's last layer must have 1 output, has {width}")


def _check_tensors(manifest: PolicyManifest, tensors: dict[str, np.ndarray]) -> None:
    required = expected_shapes(manifest)
    missing = sorted(set(required) - set(tensors))
    if missing:
        raise BundleError(f"missing tensors: {', '.join(missing)}")
    sizes = {"obs": manifest.obs_dim, "action": manifest.action_dim}
    for name, tensor in tensors.items():
        if name in required:
            want = required[name]
        elif name == "log_std" and manifest.action_head == "lattice":
            raise BundleError("tensor 'log_std' in a lattice bundle: its argmax over joint moves has no Gaussian")
        elif name in OPTIONAL_SHAPES:
            want = (sizes[OPTIONAL_SHAPES[name]],)
        elif name.startswith("critic."):
            continue
        else:
            raise BundleError(
                f"unknown tensor {name!r} (allowed: actor.K.weight/bias, obs_shift, obs_scale, log_std, "
                "critic.K.weight/bias)"
            )
        if tuple(tensor.shape) != want:
            raise BundleError(f"tensor {name!r} has shape {list(tensor.shape)}, expected {list(want)}")
    _check_critic(tensors, manifest.obs_dim)
    for name, tensor in tensors.items():
        if not bool(np.isfinite(tensor).all()):
            raise BundleError(f"tensor {name!r} has non-finite values (NaN or inf)")
    if "obs_scale" in tensors and bool((tensors["obs_scale"] == 0).any()):
        raise BundleError("tensor 'obs_scale' has zeros (the input is divided by it)")
    for name, tensor in tensors.items():
        _check_range(name, tensor)


# What evaluation can carry. It runs in float32 (largest 3.4e38, smallest normal 1.2e-38), and
# the attacks square, exponentiate and divide by what they are given: a KL divergence divides
# by exp(2 log_std), a gradient step multiplies through every layer. Far beyond any trained
# network's values, far inside float32's range: a finite 1e300 or a denormal divisor is a file
# that would fail (or yield inf) at its first step, refused here naming the tensor instead.
MAX_PARAMETER = 1e6  # |weight| and |bias|
MIN_OBS_SCALE = 1e-6  # |obs_scale|: the observation is divided by it
# The input's shift and scale are as large as what they normalise: a scenario's data volumes go
# up to MAX_DATA (its lengths to far less); (x - shift) / scale stays well inside float32.
MAX_NORMALISER = MAX_DATA  # |obs_shift| and |obs_scale|
LOG_STD_RANGE = (-20.0, 20.0)  # std from 2e-9 to 5e8; its square and inverse stay in float32


def _check_range(name: str, tensor: np.ndarray) -> None:
    if tensor.size == 0:
        return
    if name == "log_std":
        low, high = LOG_STD_RANGE
        if float(tensor.min()) < low or float(tensor.max()) > high:
            raise BundleError(
                f"tensor 'log_std' has values from {float(tensor.min()):.3g} to {float(tensor.max()):.3g}, outside "
                f"[{low:g}, {high:g}] (its exp, squared and inverted by the attacks, must stay within float32)"
            )
        return
    largest = float(np.abs(tensor).max())
    limit = MAX_NORMALISER if name in ("obs_shift", "obs_scale") else MAX_PARAMETER
    if largest > limit:
        raise BundleError(
            f"tensor {name!r} has a value of magnitude {largest:.3g}, over {limit:g} (float32 evaluation and "
            "the attacks' arithmetic must carry every value)"
        )
    if name == "obs_scale":
        smallest = float(np.abs(tensor).min())
        if smallest < MIN_OBS_SCALE:
            raise BundleError(
                f"tensor 'obs_scale' has a value of magnitude {smallest:.3g}, under {MIN_OBS_SCALE:g} (the input is "
                "divided by it: a denormal or tiny scale overflows float32)"
            )


def _sniff(data: bytes) -> None:
    """Name the usual wrong files, so the message says what was sent."""
    if data[:4] == b"PK\x03\x04":
        raise BundleError("this is a zip archive (a PyTorch .pt checkpoint?); only safetensors bundles are accepted")
    # A safetensors header length can start with the same bytes; its JSON then starts at 8.
    if data[:1] == b"\x80" and len(data) > 1 and data[1] in range(2, 6) and data[8:9] != b"{":
        raise BundleError(
            "this is a Python pickle; only safetensors bundles are accepted, and pickles are never loaded"
        )


def _no_duplicate_keys(pairs: list[tuple[str, object]]) -> dict[str, object]:
    # A repeated key would let two readers of one file see different tensors.
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        raise BundleError(f"header repeats the key {next(k for k in keys if keys.count(k) > 1)!r}")
    return dict(pairs)


def _parse_header(data: bytes) -> tuple[dict[str, object], memoryview]:
    if len(data) < 8:
        raise BundleError(f"file is truncated: {len(data)} bytes, a safetensors file has at least 8")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > len(data) - 8:
        # Said first: another kind of file reads as a huge length, and the number says nothing.
        raise BundleError(
            f"not a safetensors file, or a truncated one: its header claims {header_len} bytes but only "
            f"{len(data) - 8} follow; policies are safetensors bundles (SPEC §5), and `harvest policy import` "
            "converts SB3, CleanRL, state_dict and ONNX files"
        )
    if header_len > MAX_HEADER_BYTES:
        raise BundleError(f"header of {header_len} bytes is over the {MAX_HEADER_BYTES}-byte limit")
    try:
        header = json.loads(bytes(data[8 : 8 + header_len]).decode("utf-8"), object_pairs_hook=_no_duplicate_keys)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise BundleError("header is not valid UTF-8 JSON: not a safetensors file") from None
    if not isinstance(header, dict):
        raise BundleError("header must be a JSON object")
    return header, memoryview(data)[8 + header_len :]


def _read_manifest(header: dict[str, object]) -> tuple[PolicyManifest, dict[str, str]]:
    meta = header.pop("__metadata__", None)
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise BundleError(f"no __metadata__ with a {MANIFEST_KEY!r} entry: not a harvest policy bundle")
    if MANIFEST_KEY not in meta:
        raise BundleError(f"__metadata__ has no {MANIFEST_KEY!r} manifest (SPEC §5)")
    try:
        manifest = PolicyManifest.model_validate_json(meta[MANIFEST_KEY])
    except ValidationError as exc:
        raise BundleError(f"invalid manifest: {first_error(exc, 'manifest')}") from None
    others = {k: v for k, v in meta.items() if k != MANIFEST_KEY}
    return manifest, others


def _read_tensors(header: dict[str, object], buffer: memoryview) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    tensors: dict[str, np.ndarray] = {}
    dtypes: dict[str, str] = {}
    spans: list[tuple[int, int, str]] = []
    for name, entry in header.items():
        if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
            raise BundleError(f"tensor {name!r}: entry must have exactly dtype, shape, data_offsets")
        code, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
        if code not in _DTYPES:
            raise BundleError(f"tensor {name!r} has dtype {code!r}; only F32 and F64 are accepted")
        # Policy tensors have 1 or 2 dimensions; bounding rank and sizes before any arithmetic
        # keeps a lying header from reaching numpy with absurd shapes.
        if not isinstance(shape, list):
            raise BundleError(f"tensor {name!r}: shape must be a list of integers")
        if len(shape) > MAX_RANK:
            raise BundleError(f"tensor {name!r} has {len(shape)} dimensions; a policy tensor has at most {MAX_RANK}")
        if not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape):
            raise BundleError(f"tensor {name!r}: every dimension must be an integer in [0, 2^31)")
        if not (
            isinstance(offsets, list)
            and len(offsets) == 2
            and all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
        ):
            raise BundleError(f"tensor {name!r}: data_offsets must be [begin, end]")
        begin, end = offsets
        nbytes = math.prod(shape) * _DTYPES[code].itemsize
        if not 0 <= begin <= end <= len(buffer) or end - begin != nbytes:
            raise BundleError(f"tensor {name!r}: data_offsets {offsets} do not fit its shape or the file (truncated?)")
        array = np.frombuffer(buffer[begin:end], dtype=_DTYPES[code]).reshape(shape)
        tensors[name] = array.astype(np.float64)
        dtypes[name] = code
        spans.append((begin, end, name))
    position = 0
    for begin, end, name in sorted(spans):
        if begin < position:
            raise BundleError(f"tensor {name!r} overlaps another tensor in the data buffer")
        if begin > position:
            raise BundleError(f"{begin - position} unused bytes before tensor {name!r}: not a valid safetensors file")
        position = end
    if position != len(buffer):
        raise BundleError(f"{len(buffer) - position} bytes after the last tensor: not a valid safetensors file")
    return tensors, dtypes


def _validated(
    data: bytes, max_bytes: int
) -> tuple[PolicyManifest, dict[str, np.ndarray], dict[str, str], dict[str, str]]:
    """The one validation of a policy file: manifest, float64 arrays, other metadata, dtypes."""
    if len(data) > max_bytes:
        raise BundleError(f"policy file is {len(data)} bytes, over the limit of {max_bytes}")
    _sniff(data)
    header, buffer = _parse_header(data)
    manifest, others = _read_manifest(header)
    arrays, dtypes = _read_tensors(header, buffer)
    _check_tensors(manifest, arrays)
    return manifest, arrays, others, dtypes


def read_bundle(data: bytes, *, max_bytes: int = DEFAULT_MAX_BYTES) -> PolicyBundle:
    """Validate a policy file completely (SPEC §5) or raise BundleError with one clear line."""
    import torch

    manifest, arrays, others, dtypes = _validated(data, max_bytes)
    tensors = {name: torch.from_numpy(array) for name, array in arrays.items()}
    return PolicyBundle(manifest, tensors, hashlib.sha256(data).hexdigest(), others, dtypes)


def inspect_bundle(path: str | Path, *, max_bytes: int = DEFAULT_MAX_BYTES) -> dict[str, Any]:
    """What `harvest policy inspect` prints: sha256, manifest, each tensor's shape and stored
    dtype, other metadata. The file is validated as fully as by `load_bundle`, without torch."""
    data = _read_file(path, max_bytes)
    manifest, arrays, others, dtypes = _validated(data, max_bytes)
    return {
        "sha256": hashlib.sha256(data).hexdigest(),
        "manifest": manifest.model_dump(),
        "tensors": {name: {"shape": list(arrays[name].shape), "dtype": dtypes[name]} for name in sorted(arrays)},
        "metadata": others,
    }


def _read_file(path: str | Path, max_bytes: int) -> bytes:
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > max_bytes:
            raise BundleError(f"policy file is {size} bytes, over the limit of {max_bytes}")
        return path.read_bytes()
    except OSError as exc:
        raise BundleError(f"cannot read policy file {str(path)!r}: {exc.strerror or exc}") from None


def load_bundle(path: str | Path, *, max_bytes: int = DEFAULT_MAX_BYTES) -> PolicyBundle:
    return read_bundle(_read_file(path, max_bytes), max_bytes=max_bytes)


def encode_bundle(
    manifest: PolicyManifest,
    tensors: dict[str, Tensor],
    *,
    dtype: torch.dtype | None = None,
    metadata: dict[str, str] | None = None,
) -> bytes:
    """Serialise tensors + manifest as safetensors bytes (names sorted, header 8-byte aligned);
    dtype float32 (the default) or float64."""
    import torch

    dtype = torch.float32 if dtype is None else dtype
    code = {torch.float32: "F32", torch.float64: "F64"}[dtype]
    meta = {**(metadata or {}), MANIFEST_KEY: manifest.model_dump_json()}
    header: dict[str, object] = {"__metadata__": meta}
    chunks, offset = [], 0
    for name in sorted(tensors):
        raw = tensors[name].detach().to("cpu", dtype).contiguous().numpy().astype(_DTYPES[code], copy=False).tobytes()
        header[name] = {"dtype": code, "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + b"".join(chunks)


def bundle_bytes(bundle: PolicyBundle, *, dtype: torch.dtype | None = None) -> bytes:
    return encode_bundle(bundle.manifest, bundle.tensors, dtype=dtype, metadata=bundle.metadata)
