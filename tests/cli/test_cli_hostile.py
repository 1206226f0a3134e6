"""Every hostile policy file of the catalogue (tests/conftest.py) through the command line:
`harvest policy inspect` and `harvest evaluate` exit 2 with exactly one line on stderr, print
nothing on stdout, and nothing in the file runs."""

from __future__ import annotations

import re

from harvest_cli.main import main


def _run(capsys, argv):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _assert_refused(code: int, out: str, err: str, pattern: str) -> None:
    assert code == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("harvest: error: "), err
    assert "Traceback" not in err and "internal error" not in err
    assert re.search(pattern, lines[0], re.IGNORECASE), lines[0]


def test_policy_inspect_refuses(capsys, hostile_case, hostile_file, hostile_pattern, pickle_marker) -> None:
    _assert_refused(*_run(capsys, ["policy", "inspect", str(hostile_file)]), hostile_pattern)
    assert not pickle_marker.exists()


def test_evaluate_refuses(capsys, hostile_case, hostile_file, hostile_pattern, pickle_marker) -> None:
    argv = ["evaluate", "--scenario", "preset:paper-4-targets", "--policy", str(hostile_file), "--episodes", "1"]
    _assert_refused(*_run(capsys, argv), hostile_pattern)
    assert not pickle_marker.exists()


def test_file_over_the_size_limit(capsys, tmp_path) -> None:
    from harvest_core.policies.bundle import DEFAULT_MAX_BYTES

    big = tmp_path / "big.safetensors"
    with big.open("wb") as handle:
        handle.truncate(DEFAULT_MAX_BYTES + 1)
    _assert_refused(*_run(capsys, ["policy", "inspect", str(big)]), "over the limit")
    _assert_refused(
        *_run(capsys, ["evaluate", "--scenario", "preset:paper-4-targets", "--policy", str(big)]), "over the limit"
    )


def test_a_file_written_by_the_safetensors_library_is_inspected(capsys, tmp_path, moving_network) -> None:
    import json

    import torch
    from safetensors.torch import save_file

    path = tmp_path / "lib.safetensors"
    tensors = {k: v.to(torch.float32).contiguous() for k, v in moving_network.bundle_tensors().items()}
    save_file(tensors, str(path), metadata={"harvest.policy": moving_network.manifest.model_dump_json()})
    code, out, err = _run(capsys, ["policy", "inspect", str(path)])
    assert code == 0 and err == ""
    assert json.loads(out)["manifest"]["n_agents"] == 3
