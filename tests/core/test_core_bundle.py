"""SPEC §5: the policy file. Every hostile file is refused with one clear line and nothing in
it runs; real safetensors files (ours and the library's) are accepted both ways."""

from __future__ import annotations

import hashlib
import json
import pickle
import re
import struct

import pytest
import safetensors.torch as safetensors_torch  # a dependency of harvest (pyproject): never skipped
import torch

from harvest_core.errors import BundleError
from harvest_core.policies.bundle import (
    DEFAULT_MAX_BYTES,
    MANIFEST_KEY,
    encode_bundle,
    load_bundle,
    read_bundle,
)
from harvest_core.policies.network import PolicyNetwork, init_network
from harvest_core.sim.scenario import PRESETS


def test_hostile_file_is_refused(hostile_case: str, hostile_bytes: bytes, hostile_pattern: str, pickle_marker) -> None:
    with pytest.raises(BundleError) as info:
        read_bundle(hostile_bytes)
    message = str(info.value)
    assert message and "\n" not in message
    assert re.search(hostile_pattern, message, re.IGNORECASE), message
    assert not pickle_marker.exists()


def test_each_hostile_pattern_names_its_own_check_only(hostile_builder, tmp_path) -> None:
    """A case's pattern matches no message of a case refused by another check (cases of one
    check share its pattern): a file refused for the wrong reason would pass otherwise."""
    from tests.conftest import HOSTILE_CASES

    messages = {}
    for case in HOSTILE_CASES:
        with pytest.raises(BundleError) as info:
            read_bundle(hostile_builder(case, tmp_path / "marker"))
        messages[case] = str(info.value)
    for case, pattern in HOSTILE_CASES.items():
        wrong = [
            other
            for other, message in messages.items()
            if HOSTILE_CASES[other] != pattern and re.search(pattern, message, re.IGNORECASE)
        ]
        assert not wrong, f"{case}'s pattern {pattern!r} also matches the messages of {wrong}"


def test_hostile_file_is_refused_from_disk(hostile_case: str, hostile_file, pickle_marker) -> None:
    with pytest.raises(BundleError):
        load_bundle(hostile_file)
    assert not pickle_marker.exists()


def test_reading_never_unpickles_or_torch_loads(monkeypatch, hostile_builder, moving_bundle_bytes, tmp_path) -> None:
    """Whatever the bytes, the reader never reaches pickle or torch.load."""

    def forbidden(*args, **kwargs):
        raise AssertionError("the bundle reader called pickle / torch.load")

    for module, name in ((pickle, "loads"), (pickle, "load"), (pickle, "Unpickler"), (torch, "load")):
        monkeypatch.setattr(module, name, forbidden)
    assert read_bundle(moving_bundle_bytes).sha256
    for case in ("pickle_dict", "pickle_protocol0", "pickle_reduce_marker", "torch_save_zip", "torch_save_legacy"):
        with pytest.raises(BundleError):
            read_bundle(hostile_builder(case, tmp_path / "marker"))
    assert not (tmp_path / "marker").exists()


def test_the_pickle_payload_is_live(tmp_path, hostile_builder) -> None:
    """Control: the marker payload of the hostile catalogue really runs when unpickled, so its
    absence after read_bundle means something."""
    marker = tmp_path / "control-marker"
    data = hostile_builder("pickle_reduce_marker", marker)
    pickle.loads(data)  # noqa: S301 - our own payload, on purpose
    assert marker.read_text() == "executed"


def test_valid_bundle_round_trips(moving_bundle, moving_bundle_bytes, moving_network) -> None:
    again = read_bundle(moving_bundle_bytes)
    assert again.sha256 == hashlib.sha256(moving_bundle_bytes).hexdigest()
    assert again.manifest == moving_network.manifest
    assert set(again.tensors) == set(moving_network.bundle_tensors())
    for name, value in moving_network.bundle_tensors().items():
        torch.testing.assert_close(again.tensors[name], value.to(torch.float32).to(torch.float64), rtol=0, atol=0)
    assert all(code == "F32" for code in again.dtypes.values())
    net = PolicyNetwork.from_bundle(again)
    obs = torch.rand(3, moving_network.manifest.obs_dim, dtype=torch.float64)
    torch.testing.assert_close(net.mean_output(obs), moving_network.mean_output(obs), rtol=1e-5, atol=1e-6)


def test_float64_bundle_keeps_its_precision(moving_network) -> None:
    bundle, data = moving_network.to_bundle(dtype=torch.float64)
    assert all(code == "F64" for code in bundle.dtypes.values())
    for name, value in moving_network.bundle_tensors().items():
        torch.testing.assert_close(bundle.tensors[name], value, rtol=0, atol=0)


def test_optional_tensors_are_accepted() -> None:
    net = init_network(
        PRESETS["paper-5-targets"],
        hidden=(8,),
        activation="relu",
        action_head="unit_squash",
        critic_hidden=(6, 4),
        with_log_std=True,
    )
    bundle, data = net.to_bundle()
    assert {"log_std", "obs_shift", "obs_scale", "critic.0.weight", "critic.2.bias"} <= set(bundle.tensors)
    assert read_bundle(data).manifest.action_head == "unit_squash"


def test_size_limit(moving_bundle_bytes, tmp_path) -> None:
    n = len(moving_bundle_bytes)
    assert read_bundle(moving_bundle_bytes, max_bytes=n).sha256
    with pytest.raises(BundleError, match="over the limit"):
        read_bundle(moving_bundle_bytes, max_bytes=n - 1)
    path = tmp_path / "p.safetensors"
    path.write_bytes(moving_bundle_bytes)
    with pytest.raises(BundleError, match="over the limit"):
        load_bundle(path, max_bytes=n - 1)
    big = tmp_path / "big.safetensors"
    with big.open("wb") as handle:
        handle.truncate(DEFAULT_MAX_BYTES + 1)  # sparse: cheap, and refused before it is read
    with pytest.raises(BundleError, match="over the limit"):
        load_bundle(big)


def test_missing_file_and_directory(tmp_path) -> None:
    with pytest.raises(BundleError, match="cannot read"):
        load_bundle(tmp_path / "nope.safetensors")
    with pytest.raises(BundleError):
        load_bundle(tmp_path)


def test_wrong_n_agents_for_the_scenario(make_scenario, moving_bundle) -> None:
    two = make_scenario(agents=[{"start": [0, 0], "final": [0, 0]}] * 2)
    with pytest.raises(BundleError, match="3 agents and 4 targets"):
        moving_bundle.check_scenario(two)
    moving_bundle.check_scenario(PRESETS["paper-4-targets"])
    with pytest.raises(BundleError, match="5 targets"):
        moving_bundle.check_scenario(PRESETS["paper-5-targets"])


# ------------------------------------------------------------------ interop with safetensors


def test_file_written_by_the_safetensors_library_is_accepted(moving_network, tmp_path) -> None:
    tensors = {k: v.to(torch.float32).contiguous() for k, v in moving_network.bundle_tensors().items()}
    path = tmp_path / "lib.safetensors"
    safetensors_torch.save_file(
        tensors, str(path), metadata={MANIFEST_KEY: moving_network.manifest.model_dump_json(), "trained_by": "someone"}
    )
    bundle = load_bundle(path)
    assert bundle.manifest == moving_network.manifest
    assert bundle.metadata == {"trained_by": "someone"}
    for name, value in tensors.items():
        torch.testing.assert_close(bundle.tensors[name], value.to(torch.float64), rtol=0, atol=0)
    # And from bytes (safetensors.torch.save).
    data = safetensors_torch.save(tensors, metadata={MANIFEST_KEY: moving_network.manifest.model_dump_json()})
    assert read_bundle(data).sha256 == hashlib.sha256(data).hexdigest()


def test_float64_file_from_the_library_is_accepted(moving_network) -> None:
    tensors = {k: v.to(torch.float64).contiguous() for k, v in moving_network.bundle_tensors().items()}
    data = safetensors_torch.save(tensors, metadata={MANIFEST_KEY: moving_network.manifest.model_dump_json()})
    bundle = read_bundle(data)
    assert set(bundle.dtypes.values()) == {"F64"}


def test_our_writer_loads_with_the_safetensors_library(moving_network, tmp_path) -> None:
    for dtype in (torch.float32, torch.float64):
        _, data = moving_network.to_bundle(dtype=dtype, metadata={"note": "hello"})
        loaded = safetensors_torch.load(data)
        want = moving_network.bundle_tensors()
        assert set(loaded) == set(want)
        for name, value in want.items():
            assert loaded[name].dtype == dtype
            torch.testing.assert_close(loaded[name], value.to(dtype), rtol=0, atol=0)
        path = tmp_path / "ours.safetensors"
        path.write_bytes(data)
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata()
        assert json.loads(meta[MANIFEST_KEY]) == json.loads(moving_network.manifest.model_dump_json())
        assert meta["note"] == "hello"


def _header_len(data: bytes) -> int:
    return struct.unpack("<Q", data[:8])[0]


@pytest.mark.parametrize("header_len", [896, 1152])
def test_valid_file_whose_header_length_looks_like_a_pickle_opcode(moving_network, header_len: int) -> None:
    """A header of 896 bytes starts the file with 0x80 0x03, the bytes a protocol-3 pickle
    starts with. It is still a valid safetensors file (the library reads it) and must load."""
    for pad in range(0, 1200):
        data = encode_bundle(moving_network.manifest, moving_network.bundle_tensors(), metadata={"note": "x" * pad})
        if _header_len(data) == header_len:
            break
    else:
        pytest.fail(f"no padding made a header of {header_len} bytes: the case was not tested")
    assert data[0] == 0x80 and data[1] in (2, 3, 4, 5)
    assert set(safetensors_torch.load(data)) == set(moving_network.bundle_tensors())
    bundle = read_bundle(data)
    assert bundle.metadata["note"] == "x" * pad


def test_manifest_must_match_the_tensors(moving_network) -> None:
    tensors = moving_network.bundle_tensors()
    m = json.loads(moving_network.manifest.model_dump_json())
    for change, pattern in (
        ({"n_agents": 2}, "shape|missing"),
        ({"hidden": [64]}, "unknown tensor|shape|missing"),
        ({"n_targets": 5}, "shape"),
    ):
        data = safetensors_torch.save(
            {k: v.to(torch.float32).contiguous() for k, v in tensors.items()},
            metadata={MANIFEST_KEY: json.dumps({**m, **change})},
        )
        with pytest.raises(BundleError, match=pattern):
            read_bundle(data)


def test_a_file_that_is_not_safetensors_says_so() -> None:
    # Its first 8 bytes read as a huge length: the message says what the file is not, first.
    with pytest.raises(BundleError) as info:
        read_bundle(b"# a text file, not a policy\n" * 40)
    assert str(info.value).startswith("not a safetensors file") and "policy import" in str(info.value)
