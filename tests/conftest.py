"""Fixtures shared by every test directory: a policy whose agents move, a small-scenario
factory, the replay data folder, and the catalogue of hostile policy files."""

from __future__ import annotations

import io
import json
import pickle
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
    from harvest_core.policies.network import init_network
    from harvest_core.sim.scenario import PRESETS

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
    from harvest_core.sim.scenario import parse_scenario

    def make(**fields: Any):
        data = json.loads(json.dumps(BASE_SCENARIO))
        data.update(fields)
        return parse_scenario(data)

    return make


# ---------------------------------------------------------------- hostile policy files
# Built on demand from the moving policy; each must be refused by read_bundle, by
# `harvest policy inspect` and by `harvest evaluate` with one clear line. A test that asks for
# the fixture `hostile_case` is parametrised over every name below (see pytest_generate_tests);
# `hostile_bytes` then gives the file. HOSTILE below is the one table: name -> (a regex the
# error message must match, how the file is built).

MARKER_NAME = "PWNED-by-pickle"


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


class _Parts:
    """A valid bundle of the moving policy, taken apart, and the ways to spoil one part of it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker
        self.net = _moving_network()
        self.tensors = self.net.bundle_tensors()
        self.manifest_json = self.net.manifest.model_dump_json()
        self.header, self.buffer = valid_parts(self.tensors, self.manifest_json)
        self.good = raw_safetensors(self.header, self.buffer)

    def with_tensors(self, **changes: torch.Tensor | None) -> bytes:
        """Tensors replaced, added, or (None) left out."""
        t = {**self.tensors, **changes}
        return raw_safetensors(*valid_parts({k: v for k, v in t.items() if v is not None}, self.manifest_json))

    def with_value(self, tname: str, index: tuple[int, ...], value: float) -> bytes:
        bad = self.tensors[tname].clone()
        bad[index] = value
        return self.with_tensors(**{tname: bad})

    def with_f64(self, **changes: torch.Tensor) -> bytes:
        """Every tensor stored as F64 (so that values beyond float32 survive), some replaced."""
        from harvest_core.policies.bundle import encode_bundle

        return encode_bundle(self.net.manifest, {**self.tensors, **changes}, dtype=torch.float64)

    def with_f64_value(self, tname: str, index: tuple[int, ...], value: float) -> bytes:
        bad = self.tensors[tname].to(torch.float64).clone()
        bad[index] = value
        return self.with_f64(**{tname: bad})

    def with_manifest(self, **changes: Any) -> bytes:
        return self.with_metadata({"harvest.policy": json.dumps({**json.loads(self.manifest_json), **changes})})

    def with_metadata(self, metadata: dict[str, str] | None) -> bytes:
        h = {k: v for k, v in self.header.items() if k != "__metadata__"}
        return raw_safetensors(h if metadata is None else {"__metadata__": metadata, **h}, self.buffer)

    def with_entry(self, tname: str, **changes: Any) -> bytes:
        h = json.loads(json.dumps(self.header))
        h[tname].update(changes)
        return raw_safetensors(h, self.buffer)

    def with_offsets(self, tname: str, offsets: Callable[[dict[str, Any]], list[int]]) -> bytes:
        h = json.loads(json.dumps(self.header))
        h[tname]["data_offsets"] = offsets(h)
        return raw_safetensors(h, self.buffer)

    def with_gap(self, after: int, size: int = 8) -> bytes:
        """`size` hidden bytes in the data buffer after its first `after` bytes (0: between the
        header and the first tensor); every tensor from there on moves along, so each still
        reads its own bytes."""
        h = json.loads(json.dumps(self.header))
        for name, entry in h.items():
            begin, end = entry["data_offsets"] if name != "__metadata__" else (-1, -1)
            if begin >= after:
                entry["data_offsets"] = [begin + size, end + size]
        return raw_safetensors(h, self.buffer[:after] + b"\x7f" * size + self.buffer[after:])

    def first_end(self) -> int:
        """Where the data buffer's first tensor ends (another one starts there)."""
        return min(e["data_offsets"][1] for k, e in self.header.items() if k != "__metadata__")

    def consistent_rank(self, tname: str, rank: int) -> bytes:
        """`tname` with `rank` dimensions (its length, then ones): the same number of values,
        so the header agrees with its data offsets."""
        length = self.tensors[tname].numel()
        return self.with_entry(tname, shape=[length] + [1] * (rank - 1))

    def torch_save(self, **kwargs: Any) -> bytes:
        out = io.BytesIO()
        torch.save({"state_dict": self.tensors, "evil": _WritesMarker(self.marker)}, out, **kwargs)
        return out.getvalue()


def _raw_header(text: bytes, length: int | None = None) -> bytes:
    return struct.pack("<Q", len(text) if length is None else length) + text


def _last_entry(h: dict[str, Any]) -> str:
    return max((k for k in h if k != "__metadata__"), key=lambda k: h[k]["data_offsets"][1])


def _same_size(h: dict[str, Any], first: str, second: str) -> list[int]:
    """first's offsets, for second: two tensors of one size on one span."""
    assert (
        h[first]["data_offsets"][1] - h[first]["data_offsets"][0]
        == h[second]["data_offsets"][1] - h[second]["data_offsets"][0]
    )
    return list(h[first]["data_offsets"])


def _critic_two_outputs(p: _Parts) -> bytes:
    obs_dim = p.net.manifest.obs_dim
    return p.with_tensors(
        **{
            "critic.0.weight": torch.zeros(8, obs_dim),
            "critic.0.bias": torch.zeros(8),
            "critic.1.weight": torch.zeros(2, 8),
            "critic.1.bias": torch.zeros(2),
        }
    )


_HEADER_LIMIT_TEXT = b'{"__metadata__":{"harvest.policy":"x"}}'

# One pattern per check of harvest_core.policies.bundle, matching that check's message and no
# other's (tests/core/test_core_bundle.py holds them to it): a case refused by the wrong check
# fails.
PICKLE = "this is a Python pickle"
HEADER_LENGTH = "header claims \\d+ bytes but only \\d+ follow"
SHORT_FILE = "file is truncated: \\d+ bytes"
NOT_JSON = "header is not valid UTF-8 JSON"
NON_FINITE = "tensor .[a-z0-9_.]+. has non-finite values"
WRONG_SHAPE = "has shape \\[[0-9, ]*\\], expected"
DTYPE = "has dtype .[A-Z0-9]+.; only F32 and F64"
OFFSETS = "data_offsets \\[\\d+, \\d+\\] do not fit its shape or the file"
DIMENSION = "every dimension must be an integer in"
RANK = "has \\d+ dimensions; a policy tensor has at most"
GAP = "unused bytes before tensor"

# name -> (regex the refusal must match, case-insensitive; how to build the file).
HOSTILE: dict[str, tuple[str, Callable[[_Parts], bytes]]] = {
    "pickle_dict": (PICKLE, lambda p: pickle.dumps({k: v.tolist() for k, v in p.tensors.items()})),
    "pickle_protocol0": (
        HEADER_LENGTH,
        lambda p: pickle.dumps({"actor.0.weight": [[1.0]]}, protocol=0),
    ),
    "pickle_reduce_marker": (PICKLE, lambda p: pickle.dumps({"state": _WritesMarker(p.marker)})),
    "torch_save_zip": ("this is a zip archive", lambda p: p.torch_save()),
    "torch_save_legacy": (PICKLE, lambda p: p.torch_save(_use_new_zipfile_serialization=False)),
    "nan_weights": (NON_FINITE, lambda p: p.with_value("actor.0.weight", (3, 2), float("nan"))),
    "inf_weights": (NON_FINITE, lambda p: p.with_value("actor.0.weight", (3, 2), float("inf"))),
    "nan_obs_shift": (NON_FINITE, lambda p: p.with_value("obs_shift", (0,), float("nan"))),
    "wrong_shape": (
        WRONG_SHAPE,
        lambda p: p.with_tensors(**{"actor.0.weight": p.tensors["actor.0.weight"].T.contiguous()}),
    ),
    "wrong_output_width": (
        WRONG_SHAPE,
        lambda p: p.with_tensors(
            **{"actor.2.weight": p.tensors["actor.2.weight"][:5], "actor.2.bias": p.tensors["actor.2.bias"][:5]}
        ),
    ),
    "unknown_tensor": ("unknown tensor .evil.payload.", lambda p: p.with_tensors(**{"evil.payload": torch.zeros(3)})),
    "missing_tensor": ("missing tensors: ", lambda p: p.with_tensors(**{"actor.2.bias": None})),
    "no_metadata": ("no __metadata__ with a .harvest.policy. entry", lambda p: p.with_metadata(None)),
    "metadata_without_manifest": (
        "__metadata__ has no .harvest.policy. manifest",
        lambda p: p.with_metadata({"format": "pt"}),
    ),
    "manifest_not_json": (
        "invalid manifest: manifest: invalid JSON",
        lambda p: p.with_metadata({"harvest.policy": "{not json"}),
    ),
    "manifest_bad_version": ("invalid manifest: format_version", lambda p: p.with_manifest(format_version=2)),
    "manifest_unknown_activation": ("invalid manifest: activation", lambda p: p.with_manifest(activation="sigmoid")),
    "header_len_too_big": (
        HEADER_LENGTH,
        lambda p: _raw_header(p.good[8:], struct.unpack("<Q", p.good[:8])[0] + len(p.buffer) + 1),
    ),
    "header_len_huge": (HEADER_LENGTH, lambda p: _raw_header(p.good[8:], 2**64 - 1)),
    "header_over_limit": (
        "header of \\d+ bytes is over the \\d+-byte limit",
        lambda p: _raw_header(_HEADER_LIMIT_TEXT + b" " * (2**20 + 64 - len(_HEADER_LIMIT_TEXT))),
    ),
    "truncated": (OFFSETS, lambda p: p.good[:-10]),
    "truncated_in_header": (HEADER_LENGTH, lambda p: p.good[:40]),
    "empty": (SHORT_FILE, lambda p: b""),
    "seven_bytes": (SHORT_FILE, lambda p: p.good[:7]),
    "non_json_header": (NOT_JSON, lambda p: _raw_header(b"this is not json at all!")),
    "header_is_array": ("header must be a JSON object", lambda p: _raw_header(b"[1, 2, 3]       ")),
    "dtype_i32": (DTYPE, lambda p: p.with_entry("actor.0.bias", dtype="I32")),
    # Same byte count as the F32 tensor it replaces: only the dtype is wrong.
    "dtype_bf16": (
        DTYPE,
        lambda p: p.with_entry("actor.0.bias", dtype="BF16", shape=[2 * p.tensors["actor.0.bias"].numel()]),
    ),
    "overlapping_offsets": (
        "overlaps another tensor",
        lambda p: p.with_offsets("actor.1.bias", lambda h: _same_size(h, "actor.0.bias", "actor.1.bias")),
    ),
    "offsets_past_end": (
        OFFSETS,
        lambda p: p.with_offsets(_last_entry(p.header), lambda h: [o + 4 for o in h[_last_entry(h)]["data_offsets"]]),
    ),
    "trailing_bytes": ("\\d+ bytes after the last tensor", lambda p: p.good + b"\0" * 16),
    "entry_extra_key": (
        "entry must have exactly dtype, shape, data_offsets",
        lambda p: p.with_entry("actor.0.bias", code="import os"),
    ),
    "negative_shape": (DIMENSION, lambda p: p.with_entry("actor.0.bias", shape=[-64])),
    "rank_70": (RANK, lambda p: p.with_entry("actor.0.bias", shape=[1] * 70)),
    "dims_1e30": (DIMENSION, lambda p: p.with_entry("actor.0.bias", shape=[0, 10**30])),
    "dims_2e62_zero": (DIMENSION, lambda p: p.with_entry("actor.0.bias", shape=[0, 2**62, 2**62])),
    "deeply_nested_header": (NOT_JSON, lambda p: _raw_header(b'{"a":' * 100_000 + b"1" + b"}" * 100_000)),
    "obs_scale_zero": ("tensor .obs_scale. has zeros", lambda p: p.with_value("obs_scale", (1,), 0.0)),
    # Finite, but beyond what float32 evaluation and the attacks can carry (issue 28, D4).
    "weight_1.7e308": ("actor.0.weight.*magnitude", lambda p: p.with_f64_value("actor.0.weight", (3, 2), 1.7e308)),
    "bias_minus_1.7e308": ("actor.1.bias.*magnitude", lambda p: p.with_f64_value("actor.1.bias", (0,), -1.7e308)),
    "weight_1e7": ("actor.0.weight.*magnitude", lambda p: p.with_value("actor.0.weight", (0, 0), 1e7)),
    "obs_scale_denormal_f64": ("obs_scale.*under", lambda p: p.with_f64_value("obs_scale", (1,), 5e-324)),
    "obs_scale_denormal_f32": ("obs_scale.*under", lambda p: p.with_value("obs_scale", (1,), 1e-40)),
    # A divisor may be as large as a scenario's data (1e12), not larger.
    "obs_scale_1e20": (
        r"'obs_scale' has a value of magnitude 1e\+20, over 1e\+12",
        lambda p: p.with_value("obs_scale", (1,), 1e20),
    ),
    "log_std_minus_1e300": (
        "log_std.*outside",
        lambda p: p.with_f64(log_std=torch.full((p.net.manifest.action_dim,), -1e300, dtype=torch.float64)),
    ),
    "critic_two_outputs": ("critic.s last layer must have 1 output", _critic_two_outputs),
    "gap_before_first_tensor": (GAP, lambda p: p.with_gap(0)),
    "gap_between_tensors": (GAP, lambda p: p.with_gap(p.first_end())),
    # Shape and offsets agree (the same number of values): only the rank limit refuses it,
    # before numpy (at most 64 dimensions) would raise on the reshape.
    "rank_70_consistent": (RANK, lambda p: p.consistent_rank("actor.0.bias", 70)),
}
HOSTILE_CASES: dict[str, str] = {name: pattern for name, (pattern, _) in HOSTILE.items()}


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "hostile_case" in metafunc.fixturenames:
        metafunc.parametrize("hostile_case", list(HOSTILE_CASES))


def build_hostile(name: str, marker: Path) -> bytes:
    """The bytes of hostile policy file `name` (see HOSTILE)."""
    return HOSTILE[name][1](_Parts(marker))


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
