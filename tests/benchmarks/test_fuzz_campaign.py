"""benchmarks/fuzz_campaign.py's counting and benchmarks/fuzz_hooks.py's filter, on made-up
inputs: an ST202 is dropped only when a listed rule explains the refusal, and counted by rule;
the report's responses and failing checks are counted as schemathesis records them."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))

import fuzz_campaign  # noqa: E402
import fuzz_hooks  # noqa: E402

from service.openapi_rules import RULES  # noqa: E402


class RejectedPositiveData:  # the name is what the hook reads
    pass


class AllowHeaderMismatch:
    pass


def _case(path: str) -> Any:
    raw = {"x-harvest-rules": RULES.get((path, "post"), [])}
    return SimpleNamespace(method="POST", path=path, operation=SimpleNamespace(definition=SimpleNamespace(raw=raw)))


def _response(status: int, body: Any) -> Any:
    return SimpleNamespace(status_code=status, json=lambda: body)


def test_only_the_refusals_a_rule_explains_are_dropped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    log = tmp_path / "rules.ndjson"
    monkeypatch.setenv("HARVEST_FUZZ_RULES_LOG", str(log))
    bounds = _response(422, {"detail": "invalid request: body: bounds[0] must be [min, max] with min <= max"})
    other = _response(422, {"detail": "invalid request: body.height: Input should be a valid number"})
    drop = fuzz_hooks.filter_failure
    assert drop(None, RejectedPositiveData(), _case("/v1/scenarios"), bounds) is False
    assert drop(None, RejectedPositiveData(), _case("/v1/scenarios"), other) is True
    # the same refusal on an operation without that rule, or another check's failure, stays
    assert drop(None, RejectedPositiveData(), _case("/v1/policies"), bounds) is True
    assert drop(None, AllowHeaderMismatch(), _case("/v1/scenarios"), bounds) is True
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert lines == [{"operation": "POST /v1/scenarios", "rule": "bounds-ordered"}]


def test_the_report_is_counted_by_status_and_failing_check(tmp_path: Path) -> None:
    def finished(statuses: list[int], checks: list[tuple[str, str | None]]) -> str:
        recorder = {
            "interactions": {str(i): {"response": {"status_code": s}} for i, s in enumerate(statuses)},
            "checks": {
                "c": [
                    {"name": name, "status": "failure" if code else "success"}
                    | ({"failure_info": {"failure": {"code": code, "operation": "POST /v1/x"}}} if code else {})
                    for name, code in checks
                ]
            },
        }
        return json.dumps({"ScenarioFinished": {"recorder": recorder}})

    report = tmp_path / "r.ndjson"
    lines = [
        json.dumps({"Initialize": {}}),
        finished([200, 422, 500], [("not_a_server_error", "ST100"), ("positive_data_acceptance", None)]),
        finished([404], [("positive_data_acceptance", "ST202"), ("positive_data_acceptance", "ST202")]),
    ]
    report.write_text("\n".join(lines))
    figures = fuzz_campaign.read_report(report)
    assert figures["requests"] == 4 and figures["five_xx"] == 1
    assert figures["responses_by_status"] == {"200": 1, "404": 1, "422": 1, "500": 1}
    assert figures["failing_checks_by_code"] == {"ST100": 1, "ST202": 2}
    assert figures["distinct_failures"] == ["ST100 POST /v1/x", "ST202 POST /v1/x"]
