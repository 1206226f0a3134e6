"""How the CLI tests call the command line (`from tests.cli.cli_calls import ...`: tests is
a package): in-process through `harvest_cli.main.main(argv)` with capsys, or as the real
executable `HARVEST`."""

from __future__ import annotations

import sys

from harvest_cli.main import main

HARVEST = [sys.executable, "-m", "harvest_cli.main"]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, out: str, err: str, pattern: str = "") -> None:
    assert code == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("harvest: error: "), err
    assert "Traceback" not in err
    if pattern:
        assert pattern in lines[0], lines[0]
