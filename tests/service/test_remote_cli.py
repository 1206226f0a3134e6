"""`harvest remote evaluate` against a real HTTP server returns the local `harvest evaluate`'s
report, JUnit and exit status for the same request, and re-uses what it uploaded."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from harvest_cli.main import main
from service.config import Settings
from tests.service.live_server import Live, live_server

REQUEST = [
    "--scenario",
    "preset:paper-4-targets",
    "--attack",
    "uniform",
    "--epsilon",
    "0.05",
    "--episodes",
    "3",
    "--seed",
    "4",
]


@pytest.fixture
def live(settings: Settings) -> Iterator[Live]:
    with live_server(settings) as server:
        yield server


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    ("gate", "expected"), [('{"max_degradation": 10, "min_completion_rate": 0}', 0), ('{"max_ect": 0.001}', 1)]
)
def test_remote_matches_local(
    live: Live,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    moving_policy_file: Path,
    gate: str,
    expected: int,
) -> None:
    common = [*REQUEST, "--policy", str(moving_policy_file), "--gate", gate, "--quiet"]
    local = _run(
        capsys, "evaluate", *common, "--junit", str(tmp_path / "local.xml"), "--out", str(tmp_path / "local.json")
    )
    monkeypatch.setenv("HARVEST_TOKEN", live.token())
    remote_args = [
        "remote",
        "evaluate",
        "--url",
        live.url,
        *common,
        "--junit",
        str(tmp_path / "remote.xml"),
        "--out",
        str(tmp_path / "remote.json"),
    ]
    remote = _run(capsys, *remote_args)
    assert local[0] == remote[0] == expected, (local[2], remote[2])
    assert remote[1] == local[1]  # the report, byte for byte on stdout
    assert json.loads(remote[1])["gate"]["passed"] is (expected == 0)
    assert (tmp_path / "remote.json").read_bytes() == (tmp_path / "local.json").read_bytes()
    assert (tmp_path / "remote.xml").read_bytes() == (tmp_path / "local.xml").read_bytes()
    assert remote[2] == local[2]  # the same "gate failed" line, or nothing

    # A second run re-uses the uploaded policy (content-addressed), and says so.
    again = _run(capsys, *[a for a in remote_args if a != "--quiet"])
    assert again[0] == expected and again[1] == local[1]
    assert "re-used" in again[2] and "evaluate: 100%" in again[2]


def test_remote_scenario_file_is_uploaded_once(
    live: Live,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    moving_policy_file: Path,
) -> None:
    from harvest_client import HarvestClient
    from harvest_core.sim.scenario import PRESETS

    scenario = tmp_path / "s.json"
    scenario.write_text(PRESETS["paper-4-targets"].model_dump_json())
    token = live.token()
    monkeypatch.setenv("HARVEST_TOKEN", token)
    argv = [
        "remote",
        "evaluate",
        "--url",
        live.url,
        "--scenario",
        str(scenario),
        "--policy",
        str(moving_policy_file),
        "--episodes",
        "1",
        "--quiet",
    ]
    assert _run(capsys, *argv)[0] == 0
    assert _run(capsys, *argv)[0] == 0
    with HarvestClient(live.url, token) as api:
        assert len(list(api.iter_scenarios())) == 1 and len(list(api.iter_policies())) == 1
        assert len(list(api.iter_evaluations())) == 2


def test_remote_errors_are_one_line_and_exit_2(
    live: Live, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, moving_policy_file: Path
) -> None:
    argv = [
        "remote",
        "evaluate",
        "--url",
        live.url,
        "--scenario",
        "preset:paper-4-targets",
        "--policy",
        str(moving_policy_file),
        "--quiet",
    ]
    monkeypatch.delenv("HARVEST_TOKEN", raising=False)
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == "" and "HARVEST_TOKEN" in err and len(err.splitlines()) == 1
    monkeypatch.setenv("HARVEST_TOKEN", "hvst_not-a-key")
    code, out, err = _run(capsys, *argv)
    assert code == 2 and "401" in err and len(err.splitlines()) == 1
    monkeypatch.setenv("HARVEST_TOKEN", live.token())
    code, out, err = _run(capsys, *argv, "--episodes", "0")
    assert code == 2 and "body.episodes" in err and len(err.splitlines()) == 1


def test_remote_baseline_status_list_download_and_a_timeout_that_cancels(
    live: Live,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    moving_policy_file: Path,
) -> None:
    monkeypatch.setenv("HARVEST_TOKEN", live.token())
    remote = ["remote", "evaluate", "--url", live.url, "--policy", str(moving_policy_file), "--quiet"]
    code, base_out, _ = _run(capsys, *remote, *REQUEST, "--out", str(tmp_path / "base.json"))
    assert code == 0
    code, listing, _ = _run(capsys, "remote", "list", "--url", live.url)
    base_id = listing.split()[0]
    assert code == 0 and len(listing.splitlines()) == 1 and "succeeded" in listing

    # Champion against challenger: the baseline's conditions, seed and episodes, none repeated here.
    gate = '{"max_relative_increase": 0.5, "max_worse_conditions": 0}'
    argv = ["--scenario", "preset:paper-4-targets", "--gate", gate]
    code, out, err = _run(capsys, *remote, *argv, "--baseline", base_id)
    assert code == 0, err
    challenger = json.loads(out)
    assert (challenger["seed"], challenger["episodes"]) == (4, 3)
    assert [(b["attack"], b["delta"]) for b in challenger["baseline"]["conditions"]] == [
        ("none", 0.0),
        ("uniform", 0.0),
    ]
    assert challenger["baseline"]["source"] == f"evaluation {base_id}"
    # The same comparison locally, against the report file, judges alike.
    code, local_out, _ = _run(
        capsys,
        "evaluate",
        "--policy",
        str(moving_policy_file),
        *argv,
        "--quiet",
        "--baseline",
        str(tmp_path / "base.json"),
    )
    local = json.loads(local_out)
    assert code == 0 and local["gate"] == challenger["gate"] and local["conditions"] == challenger["conditions"]
    # A request that differs from the baseline's is refused, naming the field.
    code, _, err = _run(capsys, *remote, *argv, "--baseline", base_id, "--seed", "5")
    assert code == 2 and "seed: 5 is not the baseline's 4" in err

    code, out, _ = _run(capsys, "remote", "status", "--url", live.url, base_id)
    assert code == 0 and json.loads(out)["status"] == "succeeded"
    code, _, _ = _run(capsys, "remote", "download", "--url", live.url, base_id, "--out", str(tmp_path / "down.json"))
    assert code == 0 and json.loads((tmp_path / "down.json").read_text()) == json.loads(base_out)
    code, _, err = _run(capsys, "remote", "download", "--url", live.url, base_id, "--junit", str(tmp_path / "x.xml"))
    assert code == 2 and "no gate" in err
    code, _, err = _run(capsys, "remote", "cancel", "--url", live.url, base_id)
    assert code == 2 and "already succeeded" in err

    # Given up on, the job is cancelled, not left to run.
    slow = ["--scenario", "preset:paper-4-targets", "--attack", "pgd", "--epsilon", "0.05", "--episodes", "2000"]
    code, _, err = _run(capsys, *remote, *slow, "--timeout", "0.01")
    assert code == 2 and "cancelled it" in err, err
    job_id = err.split("evaluation ")[1].split()[0]
    code, out, _ = _run(capsys, "remote", "status", "--url", live.url, job_id)
    assert json.loads(out)["status"] in ("cancelled", "running")
    # Checked before anything is uploaded: a typo costs no upload.
    code, _, err = _run(capsys, *remote, "--scenario", "preset:paper-4-targets", "--attack", "pgdd", "--epsilon", "0.1")
    assert code == 2 and "pgdd" in err
