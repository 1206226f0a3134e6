"""Fixtures shared by every test directory: a policy whose agents move, a small-scenario
factory, the replay data folder, and the catalogue of hostile policy files."""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

# The shared folder sits next to the repository (repo_root/../shared; CI lays it out the same
# way), wherever the checkout is.
REPO_ROOT = Path(__file__).resolve().parents[1]
REPLAY_DIR = REPO_ROOT.parent / "shared" / "data" / "replay"


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # One thread, as the CLI and the workers use, so reports are bit-identical to theirs; and
    # on 2 shared cores torch's intra-op threads make a tiny policy's forward pass ~100x slower
    # under contention (20 ms against 0.12 ms measured).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def replay_dir() -> Path:
    """shared/data/replay: the paper authors' recorded trajectories."""
    if not REPLAY_DIR.is_dir():
        pytest.fail(f"replay fixtures not found at {REPLAY_DIR}")
    return REPLAY_DIR


def _moving_network():
    from harvest_core.policy import init_network
    from harvest_core.scenario import PRESETS

    net = init_network(PRESETS["paper-4-targets"], seed=0)
    # The output layer is initialised with gain 0.01, so a fresh policy barely moves; a rho
    # bias of 0.8 makes every agent fly (alpha ~ 0: east, into the x = 10 bound).
    net.actor[-1].bias.data[0::2] = 0.8
    return net


@pytest.fixture(scope="session")
def moving_network():
    """A fresh paper-4-targets policy whose agents move (rho ~ 0.8); do not modify it."""
    return _moving_network()


@pytest.fixture(scope="session")
def moving_bundle_and_bytes():
    """(PolicyBundle, file bytes) of the moving paper-4-targets policy."""
    return _moving_network().to_bundle()


@pytest.fixture(scope="session")
def moving_bundle(moving_bundle_and_bytes):
    """The moving paper-4-targets policy as a validated PolicyBundle (float32 file)."""
    return moving_bundle_and_bytes[0]


@pytest.fixture(scope="session")
def moving_bundle_bytes(moving_bundle_and_bytes) -> bytes:
    return moving_bundle_and_bytes[1]


@pytest.fixture
def moving_policy_file(tmp_path, moving_bundle_bytes) -> Path:
    path = tmp_path / "moving.safetensors"
    path.write_bytes(moving_bundle_bytes)
    return path


BASE_SCENARIO: dict[str, Any] = {
    "name": "tiny",
    "targets": [{"position": [0.0, 0.0], "data": 1.0, "bandwidth": 1.0, "k": 3.0}],
    "agents": [{"start": [0.0, 0.0], "final": [0.0, 0.0]}],
    "height": 1.0,
    "rho_max": 1.0,
    "max_steps": 10,
    "arrive_tol": 0.05,
    "bounds": None,
}


@pytest.fixture
def make_scenario() -> Callable[..., Any]:
    """make_scenario(**fields) -> a validated Scenario: one target at the origin (data 1,
    bandwidth 1, k 3), one agent hovering on it, h = 1 (so the rate there is log2(4) = 2),
    rho_max 1, max_steps 10, arrive_tol 0.05, unbounded; keyword arguments replace fields."""
    from harvest_core.scenario import parse_scenario

    def make(**fields: Any):
        data = json.loads(json.dumps(BASE_SCENARIO))
        data.update(fields)
        return parse_scenario(data)

    return make


# ---------------------------------------------------------------- hostile policy files
# Built on demand from the moving policy; each must be refused by read_bundle, by
# `harvest policy inspect` and by `harvest evaluate` with one clear line. A test that asks for
# the fixture `hostile_case` is parametrised over every name below (see pytest_generate_tests);
# `hostile_bytes` then gives the file. The value is a regex the error message must match.

MARKER_NAME = "PWNED-by-pickle"

HOSTILE_CASES: dict[str, str] = {
    "pickle_dict": "pickle",
    "pickle_protocol0": "header|safetensors|truncated",
    "pickle_reduce_marker": "pickle",
    "torch_save_zip": "zip|\\.pt",
    "torch_save_legacy": "pickle",
    "nan_weights": "non-finite",
    "inf_weights": "non-finite",
    "nan_obs_shift": "non-finite",
    "wrong_shape": "shape",
    "wrong_output_width": "shape",
    "unknown_tensor": "unknown tensor",
    "missing_tensor": "missing",
    "no_metadata": "__metadata__",
    "metadata_without_manifest": "manifest|harvest.policy",
    "manifest_not_json": "manifest",
    "manifest_bad_version": "manifest.*format_version",
    "manifest_unknown_activation": "manifest.*activation",
    "header_len_too_big": "header",
    "header_len_huge": "header",
    "header_over_limit": "header.*limit",
    "truncated": "truncated",
    "truncated_in_header": "header|truncated",
    "empty": "truncated",
    "seven_bytes": "truncated",
    "non_json_header": "JSON",
    "header_is_array": "JSON object",
    "dtype_i32": "dtype",
    "dtype_bf16": "dtype",
    "overlapping_offsets": "overlap",
    "offsets_past_end": "data_offsets|truncated",
    "trailing_bytes": "after the last tensor",
    "entry_extra_key": "exactly dtype",
    "negative_shape": "shape",
    "rank_70": "shape",
    "dims_1e30": "shape",
    "dims_2e62_zero": "shape",
    "deeply_nested_header": "JSON",
    "obs_scale_zero": "obs_scale",
    "critic_two_outputs": "critic",
}


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "hostile_case" in metafunc.fixturenames:
        metafunc.parametrize("hostile_case", list(HOSTILE_CASES))


def raw_safetensors(header: dict[str, Any], buffer: bytes, *, header_len: int | None = None) -> bytes:
    """A safetensors-shaped file from a header dict and a data buffer (no validation)."""
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text) if header_len is None else header_len) + text + buffer


def valid_parts(tensors: dict[str, torch.Tensor], manifest_json: str) -> tuple[dict[str, Any], bytes]:
    """Header dict and buffer of a valid float32 bundle with these tensors."""
    header: dict[str, Any] = {"__metadata__": {"harvest.policy": manifest_json}}
    chunks, offset = [], 0
    for name in sorted(tensors):
        raw = tensors[name].detach().to(torch.float32).contiguous().numpy().tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    return header, b"".join(chunks)


class _WritesMarker:
    """Unpickling this object writes a marker file: proof that a pickle was executed."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (exec, (f"open({self.path!r}, 'w').write('executed')",))


def build_hostile(name: str, marker: Path) -> bytes:
    """The bytes of hostile policy file `name` (see HOSTILE_CASES)."""
    import io
    import pickle

    net = _moving_network()
    tensors = net.bundle_tensors()
    manifest_json = net.manifest.model_dump_json()
    header, buffer = valid_parts(tensors, manifest_json)
    good = raw_safetensors(header, buffer)

    def with_tensor(tname: str, value: torch.Tensor) -> bytes:
        t = dict(tensors)
        t[tname] = value
        return raw_safetensors(*valid_parts(t, manifest_json))

    def with_manifest(**changes: Any) -> bytes:
        m = json.loads(manifest_json)
        m.update(changes)
        h = dict(header)
        h["__metadata__"] = {"harvest.policy": json.dumps(m)}
        return raw_safetensors(h, buffer)

    def with_entry(tname: str, **changes: Any) -> bytes:
        h = json.loads(json.dumps(header))
        h[tname].update(changes)
        return raw_safetensors(h, buffer)

    w0 = tensors["actor.0.weight"]
    if name == "pickle_dict":
        return pickle.dumps({k: v.tolist() for k, v in tensors.items()})
    if name == "pickle_protocol0":
        return pickle.dumps({"actor.0.weight": [[1.0]]}, protocol=0)
    if name == "pickle_reduce_marker":
        return pickle.dumps({"state": _WritesMarker(marker)})
    if name == "torch_save_zip":
        out = io.BytesIO()
        torch.save({"state_dict": tensors, "evil": _WritesMarker(marker)}, out)
        return out.getvalue()
    if name == "torch_save_legacy":
        out = io.BytesIO()
        torch.save({"state_dict": tensors, "evil": _WritesMarker(marker)}, out, _use_new_zipfile_serialization=False)
        return out.getvalue()
    if name in ("nan_weights", "inf_weights"):
        bad = w0.clone()
        bad[3, 2] = float("nan") if name == "nan_weights" else float("inf")
        return with_tensor("actor.0.weight", bad)
    if name == "nan_obs_shift":
        bad = tensors["obs_shift"].clone()
        bad[0] = float("nan")
        return with_tensor("obs_shift", bad)
    if name == "wrong_shape":
        return with_tensor("actor.0.weight", w0.T.contiguous())
    if name == "wrong_output_width":
        t = dict(tensors)
        t["actor.2.weight"] = t["actor.2.weight"][:5]
        t["actor.2.bias"] = t["actor.2.bias"][:5]
        return raw_safetensors(*valid_parts(t, manifest_json))
    if name == "unknown_tensor":
        return with_tensor("evil.payload", torch.zeros(3))
    if name == "missing_tensor":
        t = {k: v for k, v in tensors.items() if k != "actor.2.bias"}
        return raw_safetensors(*valid_parts(t, manifest_json))
    if name == "no_metadata":
        h = {k: v for k, v in header.items() if k != "__metadata__"}
        return raw_safetensors(h, buffer)
    if name == "metadata_without_manifest":
        h = dict(header)
        h["__metadata__"] = {"format": "pt"}
        return raw_safetensors(h, buffer)
    if name == "manifest_not_json":
        h = dict(header)
        h["__metadata__"] = {"harvest.policy": "{not json"}
        return raw_safetensors(h, buffer)
    if name == "manifest_bad_version":
        return with_manifest(format_version=2)
    if name == "manifest_unknown_activation":
        return with_manifest(activation="sigmoid")
    if name == "header_len_too_big":
        (real_len,) = struct.unpack("<Q", good[:8])
        return struct.pack("<Q", real_len + len(buffer) + 1) + good[8:]
    if name == "header_len_huge":
        return struct.pack("<Q", 2**64 - 1) + good[8:]
    if name == "header_over_limit":
        big = 2**20 + 64
        text = b'{"__metadata__":{"harvest.policy":"x"}}'
        return struct.pack("<Q", big) + text + b" " * (big - len(text))
    if name == "truncated":
        return good[:-10]
    if name == "truncated_in_header":
        return good[:40]
    if name == "empty":
        return b""
    if name == "seven_bytes":
        return good[:7]
    if name == "non_json_header":
        text = b"this is not json at all!"
        return struct.pack("<Q", len(text)) + text
    if name == "header_is_array":
        text = b"[1, 2, 3]       "
        return struct.pack("<Q", len(text)) + text
    if name == "dtype_i32":
        return with_entry("actor.0.bias", dtype="I32")
    if name == "dtype_bf16":
        # Same byte count as the F32 tensor it replaces: only the dtype is wrong.
        n = tensors["actor.0.bias"].numel()
        return with_entry("actor.0.bias", dtype="BF16", shape=[2 * n])
    if name == "overlapping_offsets":
        h = json.loads(json.dumps(header))
        # actor.1.bias points at actor.0.bias's bytes (same size): two tensors on one span.
        first, second = "actor.0.bias", "actor.1.bias"
        assert h[first]["data_offsets"][1] - h[first]["data_offsets"][0] == h[second]["data_offsets"][1] - h[second]["data_offsets"][0]
        h[second]["data_offsets"] = list(h[first]["data_offsets"])
        return raw_safetensors(h, buffer)
    if name == "offsets_past_end":
        h = json.loads(json.dumps(header))
        last = max((k for k in h if k != "__metadata__"), key=lambda k: h[k]["data_offsets"][1])
        b, e = h[last]["data_offsets"]
        h[last]["data_offsets"] = [b + 4, e + 4]
        return raw_safetensors(h, buffer)
    if name == "trailing_bytes":
        return good + b"\0" * 16
    if name == "entry_extra_key":
        return with_entry("actor.0.bias", code="import os")
    if name == "negative_shape":
        return with_entry("actor.0.bias", shape=[-64])
    if name == "rank_70":
        return with_entry("actor.0.bias", shape=[1] * 70)
    if name == "dims_1e30":
        return with_entry("actor.0.bias", shape=[0, 10**30])
    if name == "dims_2e62_zero":
        return with_entry("actor.0.bias", shape=[0, 2**62, 2**62])
    if name == "deeply_nested_header":
        text = b'{"a":' * 100_000 + b"1" + b"}" * 100_000
        return struct.pack("<Q", len(text)) + text
    if name == "obs_scale_zero":
        bad = tensors["obs_scale"].clone()
        bad[1] = 0.0
        return with_tensor("obs_scale", bad)
    if name == "critic_two_outputs":
        t = dict(tensors)
        obs_dim = net.manifest.obs_dim
        t["critic.0.weight"] = torch.zeros(8, obs_dim)
        t["critic.0.bias"] = torch.zeros(8)
        t["critic.1.weight"] = torch.zeros(2, 8)
        t["critic.1.bias"] = torch.zeros(2)
        return raw_safetensors(*valid_parts(t, manifest_json))
    raise KeyError(name)


@pytest.fixture
def pickle_marker(tmp_path) -> Path:
    """Where an executed pickle payload would write; tests assert it never appears."""
    return tmp_path / MARKER_NAME


@pytest.fixture
def hostile_pattern(hostile_case: str) -> str:
    """Regex (case-insensitive) the refusal message of `hostile_case` must match."""
    return HOSTILE_CASES[hostile_case]


@pytest.fixture(scope="session")
def hostile_builder() -> Callable[[str, Path], bytes]:
    """build_hostile(name, marker) for tests that want a particular file."""
    return build_hostile


@pytest.fixture
def hostile_bytes(hostile_case: str, pickle_marker: Path) -> bytes:
    return build_hostile(hostile_case, pickle_marker)


@pytest.fixture
def hostile_file(hostile_case: str, hostile_bytes: bytes, tmp_path) -> Path:
    path = tmp_path / f"{hostile_case}.safetensors"
    path.write_bytes(hostile_bytes)
    return path
