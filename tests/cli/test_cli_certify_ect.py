"""`harvest evaluate --certify-ect` (SPEC §6c, §8): the certified ECT per condition and the
report's brackets; the gate's max_certified_ect without it is one clear line."""

from __future__ import annotations

import json

from tests.cli.cli_calls import assert_one_line_error, run


def test_certify_ect_adds_the_bound_and_the_brackets(capsys, tiny_file) -> None:
    code, out, _ = run(
        capsys,
        "evaluate",
        "--scenario",
        str(tiny_file),
        "--policy",
        _policy(capsys, tiny_file),
        "--attack",
        "pgd",
        "--epsilon",
        "0.01",
        "--episodes",
        "1",
        "--certify-ect",
        "--quiet",
    )
    assert code == 0
    report = json.loads(out)
    nominal, pgd = report["conditions"]
    assert nominal["certified_ect_max"] >= nominal["ect"]["max"]
    assert pgd["certified_ect_max"] is None or pgd["certified_ect_max"] >= pgd["ect"]["max"]
    (bracket,) = report["certified_ect"]["worst_case_bracket"]
    assert bracket["epsilon"] == 0.01 and bracket["bracket"][0] == pgd["ect"]["max"]


def test_the_certified_gate_without_certify_ect_is_one_line(capsys, tiny_file) -> None:
    policy = _policy(capsys, tiny_file)
    code, out, err = run(
        capsys,
        "evaluate",
        "--scenario",
        str(tiny_file),
        "--policy",
        policy,
        "--attack",
        "pgd",
        "--epsilon",
        "0.01",
        "--gate",
        '{"max_certified_ect": 40}',
        "--quiet",
    )
    assert_one_line_error(code, out, err, "--certify-ect")


def _policy(capsys, scenario) -> str:
    path = scenario.parent / "p.safetensors"
    if not path.exists():
        code, _, _ = run(capsys, "policy", "init", "--scenario", str(scenario), "--out", str(path), "--seed", "1")
        assert code == 0
    return str(path)
