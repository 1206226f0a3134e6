"""`--tag` and `--episodes-csv` on the command line, against a real HTTP server: the remote CSV
is the local one byte for byte, the uploaded policy carries its tags, and a bad tag is one line
and exit 2 before anything is uploaded."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from pathlib import Path

import pytest

from harvest_cli.main import main
from service.config import Settings
from tests.cli.cli_calls import assert_one_line_error
from tests.service.live_server import Live, live_server

REQUEST = ["--scenario", "preset:paper-4-targets", "--attack", "uniform", "--epsilon", "0.05", "0.1"]
REQUEST += ["--episodes", "4", "--seed", "4", "--quiet"]


@pytest.fixture
def live(settings: Settings) -> Iterator[Live]:
    with live_server(settings) as server:
        yield server


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_remote_csv_equals_local_and_the_policy_is_tagged(
    live: Live,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    moving_policy_file: Path,
) -> None:
    from harvest_client import HarvestClient

    local = _run(
        capsys, "evaluate", *REQUEST, "--policy", str(moving_policy_file), "--episodes-csv", str(tmp_path / "l.csv")
    )
    assert local[0] == 0, local[2]
    rows = list(csv.DictReader(io.StringIO((tmp_path / "l.csv").read_text())))
    assert len(rows) == 12 and [r["episode"] for r in rows[:4]] == ["0", "1", "2", "3"]
    assert {(r["attack"], r["epsilon"]) for r in rows} == {("none", "0.0"), ("uniform", "0.05"), ("uniform", "0.1")}

    token = live.token()
    monkeypatch.setenv("HARVEST_TOKEN", token)
    remote = _run(
        capsys,
        "remote",
        "evaluate",
        "--url",
        live.url,
        *REQUEST,
        "--policy",
        str(moving_policy_file),
        "--tag",
        "name=moving,version=1.2",
        "--episodes-csv",
        str(tmp_path / "r.csv"),
    )
    assert remote[0] == 0, remote[2]
    assert remote[1] == local[1]  # the report is unchanged by the CSV beside it
    assert (tmp_path / "r.csv").read_bytes() == (tmp_path / "l.csv").read_bytes()
    with HarvestClient(live.url, token) as api:
        (policy,) = api.list_policies(name="moving").items
        assert (policy.name, policy.version) == ("moving", "1.2")
        (job,) = api.list_evaluations().items
    download = _run(capsys, "remote", "download", "--url", live.url, job.id, "--episodes-csv", str(tmp_path / "d.csv"))
    assert download[0] == 0 and (tmp_path / "d.csv").read_bytes() == (tmp_path / "l.csv").read_bytes()


@pytest.mark.parametrize(
    ("tag", "words"),
    [
        ("release=1", "unknown key 'release'; known: name, version"),
        ("name=a b", "--tag name: must start with a letter or digit"),
        ("version=2", "--tag version needs a name"),
        ("name", "write KEY=VALUE"),
        ("name=a,name=b", "name given twice"),
    ],
)
def test_bad_tags_are_one_line_before_any_upload(
    live: Live,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    moving_policy_file: Path,
    tag: str,
    words: str,
) -> None:
    from harvest_client import HarvestClient

    token = live.token()
    monkeypatch.setenv("HARVEST_TOKEN", token)
    argv = ["remote", "evaluate", "--url", live.url, *REQUEST, "--policy", str(moving_policy_file), "--tag", tag]
    assert_one_line_error(*_run(capsys, *argv), words)
    with HarvestClient(live.url, token) as api:
        assert api.list_policies().items == []
