"""benchmarks/docs_check.py on tiny documents: a quoted figure that still holds passes and a
planted stale one fails (exit 1) naming it, exactly for deterministic figures and within the
stated band for timings; output blocks, wildcards, the shared shell state, skips, unrunnable
blocks and litter in the checkout."""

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


PRINTED = "pgd         0.05    16.086  [15.003, 17.266]       100%       +15.1%  worse"


def test_deterministic_figures_are_exact_to_the_decimals_quoted(docs_check) -> None:
    assert docs_check.stale_figures("pgd 0.05 16.086 [15.003, 17.266] 100% +15.1% worse", PRINTED) == []
    assert docs_check.stale_figures("pgd 0.05 16.09 [15.0, 17.27] 100% +15% worse  # rounded", PRINTED) == []
    # The planted stale figure: the interval of an earlier bootstrap, off in the third decimal.
    stale = docs_check.stale_figures("pgd 0.05 16.086 [15.057, 17.266] 100% +15.1% worse", PRINTED)
    assert stale == [
        "quoted 15.057, now 15.003 (exact to the decimals quoted) in "
        "'pgd 0.05 16.086 [15.057, 17.266] 100% +15.1% worse'"
    ]
    assert docs_check.stale_figures("pgd 0.05 16.086 [15.003, 17.266] 100% +15.1% better", PRINTED) == [
        "not printed any more: 'pgd 0.05 16.086 [15.003, 17.266] 100% +15.1% better'"
    ]


def test_timings_get_the_stated_band_and_ignored_parts_are_not_compared(docs_check) -> None:
    assert docs_check.stale_figures("speed-up 200x", "speed-up 182x", tolerance=0.1) == []
    assert docs_check.stale_figures("speed-up 200x", "speed-up 135x", tolerance=0.1) != []
    printed = "pass: exit 0 in 31 s; policy po_8f3a (uploaded, sha256 60276c09c124)"
    quoted = "pass: exit 0 in 28 s; policy po_… (uploaded, sha256 60276c09c124)"
    assert docs_check.stale_figures(quoted, printed, ignore=[r"in \d+ s"]) == []
    assert docs_check.stale_figures(quoted, printed) != []  # 28 s is not 31 s
    assert docs_check.stale_figures(quoted.replace("0 in", "1 in"), printed, ignore=[r"in \d+ s"]) != []


def test_a_stale_figure_fails_the_run_and_is_named(docs_check, tmp_path, capsys) -> None:
    fresh = _doc(tmp_path, "```sh\n$ echo 'ECT 14.004, gate +3.85 %'\nECT 14.0, gate +3.9 %   # rounded\n```\n")
    assert docs_check.main([str(fresh)]) == 0
    stale = _doc(tmp_path, "<!-- docs-check: tolerance 0.01 -->\n```sh\n$ echo 'ECT 15.2'\nECT 14.0\n```\n")
    assert docs_check.main([str(stale)]) == 1
    assert "quoted 14.0, now 15.2 (tolerance 1%)" in capsys.readouterr().out
    # One shell for the transcript: $? is the command before's; a line no longer printed is stale.
    status = _doc(tmp_path, "```sh\n$ false\n$ echo $?\n1\n$ echo gone\nstill here\n```\n")
    assert docs_check.main([str(status)]) == 1
    out = capsys.readouterr().out
    assert "not printed any more: 'still here'" in out and "now 0" not in out


def test_an_output_block_quotes_the_block_before_and_state_carries(docs_check, tmp_path, capsys) -> None:
    text = (
        '```sh\nX=41; mkdir -p sub && cd sub\n```\n\n```sh\necho "table $((X + 1)) in ${PWD##*/}"\n```\n'
        "<!-- docs-check: output -->\n```\ntable N in sub\n```\n"
    )
    (tmp_path / "sub").mkdir()
    start = "```sh\ncd " + str(tmp_path) + "\n```\n"
    assert docs_check.main([str(_doc(tmp_path, start + text.replace("N", "42")))]) == 0
    assert docs_check.main([str(_doc(tmp_path, start + text.replace("N", "43")))]) == 1
    assert "quoted 43, now 42" in capsys.readouterr().out
    table = "```sh\nprintf '| a | 1.50 |\\n|---|---|\\n'\n```\n\n<!-- docs-check: output -->\n| a | {} |\n|---|---|\n"
    assert docs_check.main([str(_doc(tmp_path, table.format("1.50")))]) == 0
    assert docs_check.main([str(_doc(tmp_path, table.format("1.49")))]) == 1


def test_scripts_must_succeed_and_skips_are_honoured(docs_check, tmp_path, capsys) -> None:
    assert docs_check.main([str(_doc(tmp_path, "```sh\ntrue\nfalse\n```\n"))]) == 1
    assert docs_check.main([str(_doc(tmp_path, "```python\nraise SystemExit(3)\n```\n"))]) == 1
    skipped = _doc(tmp_path, "<!-- docs-check: skip needs a GPU -->\n```sh\nfalse\n```\n")
    assert docs_check.main([str(skipped)]) == 0 and "not run: needs a GPU" in capsys.readouterr().out
    server = _doc(tmp_path, "```sh\ncurl -s $API/healthz\n```\n")
    assert docs_check.main(["--no-server", str(server)]) == 0 and "needs the service" in capsys.readouterr().out
    # A CI job's YAML cannot run here: it must say so, or the check fails.
    assert docs_check.main([str(_doc(tmp_path, "```yaml\nrun: harvest remote evaluate\n```\n"))]) == 1
    marked = _doc(tmp_path, "<!-- docs-check: skip a CI job -->\n```yaml\nrun: harvest remote evaluate\n```\n")
    assert docs_check.main([str(marked)]) == 0
    assert docs_check.main([str(_doc(tmp_path, "```sh\nmake run\n```\n"))]) == 1
    assert "`make run` does not return" in capsys.readouterr().out
    assert docs_check.main([str(_doc(tmp_path, "<!-- docs-check: bogus -->\n```sh\ntrue\n```\n"))]) == 2


def test_a_block_that_litters_the_checkout_fails(docs_check, tmp_path, capsys) -> None:
    litter = REPO / "docs-check-litter.md"
    try:
        assert docs_check.main([str(_doc(tmp_path, f"```sh\ntouch {litter.name}\n```\n"))]) == 1
        assert "left files in the checkout or changed tracked ones: docs-check-litter.md" in capsys.readouterr().out
    finally:
        litter.unlink(missing_ok=True)


def test_a_timeout_stops_what_the_block_started(docs_check, tmp_path, capsys) -> None:
    pid_file = tmp_path / "pid"
    doc = _doc(tmp_path, f"```sh\nsleep 60 & echo $! > {pid_file}; wait\n```\n")
    assert docs_check.main(["--timeout", "1", str(doc)]) == 1
    assert "timed out after 1 s" in capsys.readouterr().out
    # The sleep held the block's output pipe, so the check returning means it has exited: gone, or
    # a zombie not yet reaped by whoever inherited it.
    stat = Path(f"/proc/{int(pid_file.read_text())}/stat")
    assert not stat.exists() or stat.read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")


def test_a_commands_stderr_is_its_own_output(docs_check, tmp_path) -> None:
    doc = _doc(tmp_path, "```sh\n$ echo 'error 3' >&2; echo out\nerror 3\n$ echo next\nnext\n```\n")
    assert docs_check.main([str(doc)]) == 0
