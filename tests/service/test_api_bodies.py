"""Issue 12, defects 3-5: what a JSON body may be, and what a request may ask for.

Each was found by a hostile campaign against `harvest serve`; each test failed before its fix."""

from __future__ import annotations

import json
from typing import Any

import pytest

from tests.service.api_helpers import assert_problem, bearer, scenario_json, upload

EVAL = "/v1/evaluations"


def _json(token: str, **headers: str) -> dict[str, str]:
    return bearer(token) | {"Content-Type": "application/json"} | headers


@pytest.fixture
def policy_id(client: Any, token: str, policy_bytes: bytes) -> str:
    response = upload(client, token, policy_bytes)
    assert response.status_code == 201
    return response.json()["id"]


@pytest.mark.parametrize("name", ["episodes", "seed"])
def test_a_5000_digit_integer_is_a_422_naming_its_field(client: Any, token: str, policy_id: str, name: str) -> None:
    raw = json.dumps({"scenario": "preset:paper-4-targets", "policy": policy_id}).replace(
        "}", f', "{name}": {"9" * 5000}}}'
    )
    body = assert_problem(client.post(EVAL, content=raw, headers=_json(token)), 422)
    assert [e["field"] for e in body["errors"]] == [f"body.{name}"]


def test_a_long_integer_inside_the_gate_names_the_gate(client: Any, token: str, policy_id: str) -> None:
    raw = json.dumps({"scenario": "preset:paper-4-targets", "policy": policy_id}).replace(
        "}", f', "gate": {{"max_ect": {"1" * 5000}}}}}'
    )
    body = assert_problem(client.post(EVAL, content=raw, headers=_json(token)), 422)
    assert body["errors"][0]["field"].startswith("body.gate")


@pytest.mark.parametrize(
    ("content_type", "detail"),
    [
        (None, "a JSON body needs Content-Type: application/json"),
        ("text/plain", "this operation takes application/json, not text/plain"),
        (
            "application/x-www-form-urlencoded",
            "this operation takes application/json, not application/x-www-form-urlencoded",
        ),
        ("application/json; charset=latin-1", "JSON must be UTF-8 (RFC 8259), not charset=latin-1"),
    ],
)
@pytest.mark.parametrize("path", [EVAL, "/v1/scenarios"])
def test_json_under_another_media_type_is_a_415(
    client: Any, token: str, path: str, content_type: str | None, detail: str
) -> None:
    headers = bearer(token) | ({"Content-Type": content_type} if content_type else {})
    raw = json.dumps(
        scenario_json()
        if path.endswith("scenarios")
        else {"scenario": "preset:paper-4-targets", "policy": "po_" + "0" * 24}
    )
    body = assert_problem(client.post(path, content=raw.encode(), headers=headers), 415)
    assert body["detail"] == detail


def test_json_with_a_json_suffix_or_utf8_charset_is_accepted(client: Any, token: str) -> None:
    raw = json.dumps(scenario_json()).encode()
    for content_type in ("application/json; charset=utf-8", "application/scenario+json", "Application/JSON"):
        assert (
            client.post(
                "/v1/scenarios", content=raw, headers=bearer(token) | {"Content-Type": content_type}
            ).status_code
            == 201
        )


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be", "utf-32", "utf-8-sig"])
def test_a_body_not_in_utf8_is_refused(client: Any, token: str, encoding: str) -> None:
    raw = json.dumps(scenario_json()).encode(encoding)
    body = assert_problem(client.post("/v1/scenarios", content=raw, headers=_json(token)), 422)
    assert "UTF-8" in body["detail"]


def test_nan_and_infinity_are_not_json(client: Any, token: str) -> None:
    raw = json.dumps(scenario_json()).replace('"height": 0.5', '"height": NaN').encode()
    assert "NaN" in assert_problem(client.post("/v1/scenarios", content=raw, headers=_json(token)), 422)["detail"]


# -- defect 5: duplicates, negative zero, a gate that can never pass ---------------------


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"attacks": ["uniform", "uniform"], "epsilons": [0.05]}, "body.attacks[1]"),
        ({"attacks": ["uniform"], "epsilons": [0.05, 0.05]}, "body.epsilons[1]"),
        ({"attacks": ["uniform"], "epsilons": [0.0, -0.0]}, "body.epsilons[1]"),
        ({"gate": {"max_degradation": -5}}, "body.gate.max_degradation"),
        ({"gate": {"max_degradation": -1}}, "body.gate.max_degradation"),
    ],
)
def test_requests_that_cannot_mean_what_they_say_are_refused(
    client: Any, token: str, policy_id: str, changes: dict, field: str
) -> None:
    request = {"scenario": "preset:paper-4-targets", "policy": policy_id, "episodes": 1} | changes
    body = assert_problem(client.post(EVAL, json=request, headers=bearer(token)), 422)
    assert body["errors"][0]["field"] == field, body


def test_negative_zero_is_reported_as_zero(client: Any, token: str, policy_id: str) -> None:
    request = {
        "scenario": "preset:paper-4-targets",
        "policy": policy_id,
        "episodes": 1,
        "attacks": ["uniform"],
        "epsilons": [-0.0],
    }
    response = client.post(EVAL, json=request, headers=bearer(token))
    assert response.status_code == 202, response.text
    assert json.dumps(response.json()["epsilons"]) == "[0.0]"
