"""`harvest policy import --from sb3` on damaged and hostile zips (issue 28, D5 and D6): each is one
line on stderr naming the file and what is wrong with it, exit 2, no traceback, no warning; a zip
bomb is read no further than the cap, whatever sizes it declares."""

from __future__ import annotations

import io
import json
import struct
import tracemalloc
import zipfile
from pathlib import Path

import pytest
import torch

from harvest_cli.main import main
from harvest_core.policies import sb3_zip

DATA_JSON = json.dumps({"policy_kwargs": {}, "policy_class": {"__module__": "stable_baselines3.common.policies"}})


def _state_dict_bytes(protocol: int = 2) -> bytes:
    out = io.BytesIO()
    tensors = {
        "mlp_extractor.policy_net.0.weight": torch.zeros(8, 10),
        "mlp_extractor.policy_net.0.bias": torch.zeros(8),
        "action_net.weight": torch.zeros(6, 8),
        "action_net.bias": torch.zeros(6),
    }
    torch.save(tensors, out, pickle_protocol=protocol)
    return out.getvalue()


def _zip(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return out.getvalue()


def _patch(raw: bytes, member: str, *, local: tuple[int, bytes], central: tuple[int, bytes]) -> bytes:
    """Overwrite a field of `member`'s local header and of its central directory entry."""
    data = bytearray(raw)
    name = member.encode()
    for signature, (offset, value) in ((b"PK\x03\x04", local), (b"PK\x01\x02", central)):
        name_at = 30 if signature == b"PK\x03\x04" else 46
        start = 0
        while (start := data.find(signature, start)) >= 0:
            if data[start + name_at : start + name_at + len(name)] == name:
                data[start + offset : start + offset + len(value)] = value
                break
            start += 1
    return bytes(data)


def _run(capsys: pytest.CaptureFixture[str], path: Path, tmp_path: Path) -> tuple[int, str]:
    code = main(["policy", "import", "--from", "sb3", str(path), "--out", str(tmp_path / "p.safetensors")])
    captured = capsys.readouterr()
    return code, captured.err


def _good() -> bytes:
    return _zip({"data": DATA_JSON.encode(), "policy.pth": _state_dict_bytes()})


CASES = {
    "nested_json": (lambda: _zip({"data": b"[" * 100_000 + b"]" * 100_000}), "nested too deeply"),
    "deflate64": (
        lambda: _patch(_good(), "policy.pth", local=(8, struct.pack("<H", 9)), central=(10, struct.pack("<H", 9))),
        "compression method 9",
    ),
    "encrypted": (
        lambda: _patch(_good(), "data", local=(6, struct.pack("<H", 1)), central=(8, struct.pack("<H", 1))),
        "encrypted",
    ),
    "crc_mismatch": (
        lambda: _patch(_good(), "data", local=(14, b"\0\0\0\0"), central=(16, b"\0\0\0\0")),
        "corrupt",
    ),
    "corrupt_stream": (lambda: _corrupt_stream(), "corrupt"),
}


def _corrupt_stream() -> bytes:
    raw = bytearray(_good())
    start = raw.find(b"PK\x03\x04", raw.find(b"policy.pth") - 30)
    name_len, extra_len = struct.unpack("<HH", raw[start + 26 : start + 30])
    body = start + 30 + name_len + extra_len
    raw[body : body + 16] = b"\xff" * 16  # an invalid deflate block type
    return bytes(raw)


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_zip_is_one_line_naming_the_problem(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, case: str
) -> None:
    build, words = CASES[case]
    path = tmp_path / f"{case}.zip"
    path.write_bytes(build())
    code, err = _run(capsys, path, tmp_path)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "internal error" not in err and words in err and path.name in err, err


def test_a_protocol_4_pickle_is_one_line_and_no_torch_warning(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """torch's safe loader reads protocol 2 only; it used to warn (two lines) and then be called
    a file of "Python objects other than tensors"."""
    path = tmp_path / "model.zip"
    path.write_bytes(_zip({"data": DATA_JSON.encode(), "policy.pth": _state_dict_bytes(protocol=4)}))
    code, err = _run(capsys, path, tmp_path)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "pickle protocol 4" in err and "model.zip" in err and "Warning" not in err, err


def test_a_good_zip_imports(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "model.zip"
    path.write_bytes(_good())
    code, err = _run(capsys, path, tmp_path)
    assert code == 0 and err == "", err


def test_a_zip_bomb_is_read_no_further_than_the_cap(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A member declaring 1 kB that inflates to 64 MiB: memory stays far below what it inflates to."""
    monkeypatch.setattr(sb3_zip, "MAX_MEMBER_BYTES", 4 * 2**20)
    bomb = _zip({"data": DATA_JSON.encode(), "policy.pth": b"\0" * (64 * 2**20)})
    size = struct.pack("<I", 1000)
    path = tmp_path / "bomb.zip"
    path.write_bytes(_patch(bomb, "policy.pth", local=(22, size), central=(24, size)))
    tracemalloc.start()
    try:
        code, err = _run(capsys, path, tmp_path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert code == 2 and len(err.splitlines()) == 1 and "bomb.zip" in err and "internal error" not in err, err
    assert peak < 16 * 2**20, peak


def test_a_member_declaring_more_than_the_cap_is_refused_before_inflating(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sb3_zip, "MAX_MEMBER_BYTES", 2**20)
    path = tmp_path / "big.zip"
    path.write_bytes(_zip({"data": DATA_JSON.encode(), "policy.pth": b"\0" * (2 * 2**20)}))
    code, err = _run(capsys, path, tmp_path)
    assert code == 2 and "big.zip" in err and "over" in err, err
