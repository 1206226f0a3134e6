"""harvest_cli.errors: every command's errors are one line and exit 2 (SPEC §8); a user error
says `error:`, a bug says `internal error:`, with a traceback only under HARVEST_DEBUG."""

from __future__ import annotations

import argparse
import re

import pytest

from harvest_cli import errors
from harvest_cli.main import main
from harvest_core.errors import HarvestError


def _fails_with(exc: BaseException):
    def command(*_args: object) -> int:
        raise exc

    return command


def test_user_error_internal_error_and_debug(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(errors.DEBUG_VARIABLE, raising=False)
    assert errors.run_command(_fails_with(HarvestError("bad\n  input")), None) == errors.EXIT_ERROR
    assert capsys.readouterr().err == "harvest: error: bad input\n"
    assert errors.run_command(_fails_with(KeyError("k")), None) == errors.EXIT_ERROR
    assert capsys.readouterr().err == "harvest: internal error: KeyError: 'k' (set HARVEST_DEBUG=1 for a traceback)\n"
    monkeypatch.setenv(errors.DEBUG_VARIABLE, "1")
    assert errors.run_command(_fails_with(KeyError("k")), None) == errors.EXIT_ERROR
    err = capsys.readouterr().err
    assert err.startswith("Traceback") and err.endswith("harvest: internal error: KeyError: 'k'\n")
    assert errors.run_command(_fails_with(HarvestError("bad")), None) == errors.EXIT_ERROR
    assert capsys.readouterr().err == "harvest: error: bad\n"  # a user error never has a traceback
    assert errors.run_command(_fails_with(KeyboardInterrupt()), None) == errors.EXIT_ERROR
    assert capsys.readouterr().err == "harvest: interrupted\n"
    assert errors.run_command(lambda _args: None, None) == errors.EXIT_OK


def test_service_commands_share_it(
    tmp_path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bug in a service command is an internal error like anywhere else; a setting the user
    got wrong is a user error."""
    import service.auth

    monkeypatch.delenv(errors.DEBUG_VARIABLE, raising=False)
    monkeypatch.setenv("HARVEST_DATABASE_URL", f"sqlite:///{tmp_path / 'h.db'}")
    monkeypatch.setattr(service.auth, "create_key", _fails_with(RuntimeError("boom")))
    assert main(["apikey", "create", "--name", "x", "--create-database"]) == 2
    assert capsys.readouterr().err.startswith("harvest: internal error: RuntimeError: boom")
    monkeypatch.setenv("HARVEST_DATABASE_URL", "mysql://nope")
    assert main(["apikey", "list"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("harvest: error:") and err.count("\n") == 1


def test_one_exit_status_table() -> None:
    """Two modules had their own EXIT_ERROR; now only harvest_cli.errors defines one."""
    import harvest_cli.core_commands
    import harvest_cli.service_commands
    import harvest_cli.train_command

    for module in (harvest_cli.core_commands, harvest_cli.service_commands, harvest_cli.train_command):
        assert getattr(module, "EXIT_ERROR", errors.EXIT_ERROR) is errors.EXIT_ERROR
    assert not hasattr(harvest_cli.train_command, "_Parser")


@pytest.mark.parametrize(("text", "value"), [("3", 3), ("3e6", 3_000_000), ("0", 0), ("9007199254740993", 2**53 + 1)])
def test_integer_at_least_takes_whole_numbers_exactly(text: str, value: int) -> None:
    assert errors.integer_at_least(0)(text) == value


@pytest.mark.parametrize("text", ["-1", "2.5", "x", "", "inf", "nan", "1e400"])
def test_integer_at_least_names_what_it_refuses(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(repr(text))):
        errors.integer_at_least(0)(text)


@pytest.mark.parametrize(
    "argv",
    [
        ["serve", "--workers", "-1"],
        ["serve", "--api-workers", "0"],
        ["train", "--scenario", "preset:paper-4-targets", "--out", "x.safetensors", "--steps", "2.5"],
    ],
)
def test_serve_and_train_share_one_integer_option_type(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == errors.EXIT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "must be an integer >= " in err
