"""`harvest apikey | db | worker | serve`: output, exit codes, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from harvest_cli.main import main
from harvest_store.db import Database
from service.auth import authenticate


@pytest.fixture
def env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    monkeypatch.setenv("HARVEST_DATABASE_URL", url)
    monkeypatch.setenv("HARVEST_DATA_DIR", str(tmp_path / "data"))
    return url


def test_apikey_lifecycle(env: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # No database there yet: a key in a fresh one would be a token no server knows.
    assert main(["apikey", "create", "--name", "ci bot"]) == 2
    err = capsys.readouterr().err
    assert f"no database at {tmp_path / 'cli.db'}" in err and "--create-database" in err and err.count("\n") == 1
    assert not (tmp_path / "cli.db").exists()
    assert main(["apikey", "create", "--name", "ci bot", "--create-database"]) == 0
    captured = capsys.readouterr()
    out = captured.out
    token = out.strip()
    assert out == token + "\n"  # the token alone, for TOKEN=$(harvest apikey create ...)
    assert f"written to SQLite {tmp_path / 'cli.db'}" in captured.err
    db = Database(env)
    owner = authenticate(db, token)
    assert owner is not None
    assert main(["apikey", "list"]) == 0
    listing = capsys.readouterr().out
    assert owner in listing and "ci bot" in listing and "active" in listing and token not in listing
    assert main(["apikey", "revoke", owner]) == 0
    assert authenticate(db, token) is None
    main(["apikey", "list"])
    assert "revoked" in capsys.readouterr().out
    db.dispose()


def test_errors_are_one_line_and_exit_2(
    env: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    assert main(["apikey", "revoke", "key_nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no API key 'key_nope'" in err
    assert main(["apikey", "create", "--name", "  "]) == 2
    assert "name" in capsys.readouterr().err
    monkeypatch.setenv("HARVEST_DATABASE_URL", "postgresql+psycopg://nobody@127.0.0.1:1/none")
    assert main(["db", "upgrade"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("harvest: error: database error") and err.count("\n") == 1
    monkeypatch.setenv("HARVEST_LEASE_SECONDS", "-1")
    assert main(["worker"]) == 2
    assert "HARVEST_LEASE_SECONDS" in capsys.readouterr().err


def test_db_upgrade_is_idempotent(env: str, capsys: pytest.CaptureFixture[str]) -> None:
    from service.migrate import head_revision

    assert main(["db", "upgrade"]) == 0
    assert main(["db", "upgrade"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"database at revision {head_revision()}"] * 2


def test_serve_refuses_a_busy_port(env: str, capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["serve", "--port", str(port), "--workers", "0"]) == 2
    assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err
