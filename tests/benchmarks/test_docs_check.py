"""benchmarks/docs_check.py on tiny documents: a quoted figure that still holds passes, a stale
one fails (exit 1) naming it, a failing script fails, a skip directive skips, and a block that
leaves a file in the checkout fails."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def docs_check():
    spec = importlib.util.spec_from_file_location("docs_check", REPO / "benchmarks" / "docs_check.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["docs_check"] = module
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def _doc(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "doc.md"
    path.write_text(text)
    return path


def test_figures_within_tolerance_pass_and_stale_ones_fail(docs_check, tmp_path, capsys) -> None:
    fresh = _doc(tmp_path, "```sh\n$ echo 'ECT 14.004, gate +3.85 %'\nECT 14.0, gate +3.8 %   # rounded\n```\n")
    assert docs_check.main([str(fresh)]) == 0
    stale = _doc(tmp_path, "<!-- docs-check: tolerance 0.01 -->\n```sh\n$ echo 'ECT 15.2'\nECT 14.0\n```\n")
    assert docs_check.main([str(stale)]) == 1
    assert "quoted 14, now 15.2" in capsys.readouterr().out
    # One shell for the transcript: $? is the command before's; a line no longer printed is stale.
    status = _doc(tmp_path, "```sh\n$ false\n$ echo $?\n1\n$ echo gone\nstill here\n```\n")
    assert docs_check.main([str(status)]) == 1
    out = capsys.readouterr().out
    assert "not printed any more: 'still here'" in out and "now 0" not in out


def test_scripts_must_succeed_and_skips_are_honoured(docs_check, tmp_path, capsys) -> None:
    assert docs_check.main([str(_doc(tmp_path, "```sh\ntrue\nfalse\n```\n"))]) == 1
    skipped = _doc(tmp_path, "<!-- docs-check: skip needs a GPU -->\n```sh\nfalse\n```\n")
    assert docs_check.main([str(skipped)]) == 0 and "skip: needs a GPU" in capsys.readouterr().out
    server = _doc(tmp_path, "```sh\ncurl -s $API/healthz\n```\n")
    assert docs_check.main([str(server)]) == 0 and "needs a server" in capsys.readouterr().out


def test_a_block_that_litters_the_checkout_fails(docs_check, tmp_path, capsys) -> None:
    litter = REPO / "docs-check-litter.md"
    try:
        assert docs_check.main([str(_doc(tmp_path, f"```sh\ntouch {litter.name}\n```\n"))]) == 1
        assert "left files in the checkout: docs-check-litter.md" in capsys.readouterr().out
    finally:
        litter.unlink(missing_ok=True)


def test_a_commands_stderr_is_its_own_output(docs_check, tmp_path) -> None:
    doc = _doc(tmp_path, "```sh\n$ echo 'error 3' >&2; echo out\nerror 3\n$ echo next\nnext\n```\n")
    assert docs_check.main([str(doc)]) == 0
