"""Commands that run no policy network start without importing torch (issue 14 item 9):
`import torch` is most of a second of start-up, and these commands never need it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
POLICY = str(REPO / "policies" / "paper-4-targets.safetensors")
REPORT = str(REPO / "tests" / "cli" / "data" / "report.json")

# Run the command in a fresh interpreter, then say whether torch got imported.
PROBE = """
import contextlib, io, json, sys
from harvest_cli.main import main
out = io.StringIO()
with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
    try:
        code = main(sys.argv[1:])
    except SystemExit as exc:
        code = exc.code
print(json.dumps({"code": code, "torch": "torch" in sys.modules, "out": out.getvalue()}))
"""


def probe(*argv: str, env: dict[str, str] | None = None) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=120, cwd=REPO, env=env
    )
    assert done.returncode == 0, done.stderr[-500:]
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["--version"],
        ["presets"],
        ["policy", "inspect", POLICY],
        ["report", "summary", REPORT],
        ["evaluate", "--help"],
    ],
)
def test_command_does_not_import_torch(argv: list[str]) -> None:
    result = probe(*argv)
    assert result["code"] == 0
    assert not result["torch"], f"`harvest {' '.join(argv)}` imported torch"


def test_remote_evaluate_does_not_import_torch() -> None:
    # The server evaluates; the client only uploads files. Port 9 (discard) refuses at once.
    env = {**os.environ, "HARVEST_TOKEN": "not-a-key"}
    result = probe(
        "remote",
        "evaluate",
        "--url",
        "http://127.0.0.1:9",
        "--scenario",
        "preset:paper-4-targets",
        "--policy",
        POLICY,
        env=env,
    )
    assert result["code"] == 2 and not result["torch"]


def test_policy_inspect_without_torch_prints_the_validated_bundle() -> None:
    result = probe("policy", "inspect", POLICY)
    info = json.loads(result["out"])
    assert info["manifest"]["n_agents"] == 3 and info["tensors"]["actor.0.weight"] == {
        "shape": [64, 10],
        "dtype": "F32",
    }
    assert isinstance(info["metadata"]["harvest.training"], dict)


def test_policy_inspect_without_torch_still_refuses_a_bad_file(tmp_path) -> None:
    data = bytearray(Path(POLICY).read_bytes())
    data[-4:] = b"\x00\x00\xc0\x7f"  # the last float32 becomes NaN
    bad = tmp_path / "nan.safetensors"
    bad.write_bytes(bytes(data))
    result = probe("policy", "inspect", str(bad))
    assert result["code"] == 2 and not result["torch"]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--scenario", "preset:nope", "--policy", POLICY], "nope"),
        (["--scenario", "preset:paper-4-targets", "--policy", "missing.safetensors"], "missing.safetensors"),
        (["--scenario", "preset:paper-4-targets", "--policy", POLICY, "--gate", "{bad"], "gate"),
        (["--scenario", "preset:paper-4-targets", "--policy", POLICY, "--gate", '{"max_ect": "x"}'], "max_ect"),
        (["--scenario", "preset:paper-4-targets", "--policy", POLICY, "--attack", "pgd", "--epsilon", "2"], "limit"),
    ],
)
def test_bad_evaluate_input_is_reported_before_torch_is_imported(extra: list[str], needle: str) -> None:
    result = probe("evaluate", *extra)
    assert result["code"] == 2 and not result["torch"], extra
