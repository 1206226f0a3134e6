"""The rules between fields or inside a file (service/openapi_rules.py) as the server applies
them: for each rule in the document's `x-harvest-rules`, a request that breaks it, whose
refusal the rule's `refusal` must match (else the fuzz campaign would count it as a
schema-allowed request refused: ST202); and refusals no rule announces stay unexplained."""

from __future__ import annotations

from typing import Any

import pytest

from service.main import create_app
from service.openapi_rules import RULES, rule_explaining
from tests.service.api_helpers import bearer, scenario_json, upload

_EVALUATION = {"scenario": "preset:paper-4-targets"}

# rule id -> (operation, the request's body or upload) that breaks that rule alone
BREAKS: dict[str, tuple[str, Any]] = {
    "bounds-ordered": ("scenario", {"bounds": [[0, 10], [6, 5]]}),
    "agents-inside-bounds": ("scenario", {"agents": [{"start": [11, 1], "final": [7, 9]}]}),
    "file-is-a-policy": ("upload", {"file": b"not a safetensors file"}),
    "action-head-for-onnx": ("upload", {"action_head": "lattice"}),
    "attacks-need-epsilons": ("evaluation", {"attacks": ["uniform"]}),
    "epsilons-need-an-attack": ("evaluation", {"epsilons": [0.1]}),
    "own-epsilons-of-listed-attacks": (
        "evaluation",
        {"attacks": ["uniform"], "epsilons": [0.1], "attack_epsilons": {"pgd": [0.1]}},
    ),
    "epsilon-means-something": ("evaluation", {"attacks": ["delay"], "epsilons": [0.5]}),
    "settings-of-listed-attacks": (
        "evaluation",
        {"attacks": ["uniform"], "epsilons": [0.1], "attack_settings": {"pgd": {}}},
    ),
    "components-of-observation-attacks": (
        "evaluation",
        {"attacks": ["uniform"], "epsilons": [0.1], "attack_settings": {"uniform": {"components": "agent:9"}}},
    ),
    "gate-has-a-threshold": ("evaluation", {"gate": {}}),
    "gate-inputs": ("evaluation", {"gate": {"max_certified_ect": 10.0}}),
    "radius-epsilon-means-something": ("evaluation", {"radius": {"attack": "delay", "max_epsilon": 0.5}}),
}


def _send(client: Any, token: str, policy: bytes, kind: str, change: dict[str, Any]) -> tuple[str, Any]:
    if kind == "scenario":
        return "/v1/scenarios", client.post("/v1/scenarios", json=scenario_json() | change, headers=bearer(token))
    if kind == "upload":
        files = {"file": ("p.safetensors", change.get("file", policy), "application/octet-stream")}
        data = {k: v for k, v in change.items() if k != "file"}
        return "/v1/policies", client.post("/v1/policies", files=files, data=data, headers=bearer(token))
    policy_id = upload(client, token, policy).json()["id"]
    body = _EVALUATION | {"policy": policy_id} | change
    return "/v1/evaluations/check", client.post("/v1/evaluations/check", json=body, headers=bearer(token))


def test_every_rule_is_in_the_document_and_has_a_case() -> None:
    doc = create_app().openapi()
    for (path, method), rules in RULES.items():
        assert doc["paths"][path][method]["x-harvest-rules"] == rules
        assert all(f"(`{r['id']}`)" in doc["paths"][path][method]["description"] for r in rules)
    assert {r["id"] for rules in RULES.values() for r in rules} == set(BREAKS)


@pytest.mark.parametrize("rule", sorted(BREAKS))
def test_a_request_breaking_a_rule_is_refused_as_the_rule_says(
    client: Any, token: str, policy_bytes: bytes, rule: str
) -> None:
    kind, change = BREAKS[rule]
    path, response = _send(client, token, policy_bytes, kind, change)
    assert response.status_code == 422, response.text
    assert rule_explaining(RULES[(path, "post")], 422, response.json()) == rule, response.json()["detail"]


def test_other_refusals_are_not_explained(client: Any, token: str) -> None:
    """A refusal no rule announces (here a type error the schema states) stays a failure."""
    rules = RULES[("/v1/scenarios", "post")]
    response = client.post("/v1/scenarios", json=scenario_json() | {"height": "high"}, headers=bearer(token))
    assert response.status_code == 422
    assert rule_explaining(rules, 422, response.json()) is None
    assert rule_explaining(rules, 400, {"detail": "bounds[0] must be [min, max] with min <= max"}) is None


def test_what_the_schema_allows_and_the_rules_do_not_forbid_is_accepted(
    client: Any, token: str, policy_bytes: bytes
) -> None:
    """The three refusals issue 28's campaign left (schemathesis ST202) now have a meaning:
    bounds with min = max pin a coordinate, a radius tolerance at or above max_epsilon is one
    probe, and 5.0 is an integer (JSON Schema's, which the document promises)."""
    corridor = scenario_json() | {"bounds": [[0, 10], [1, 1]]}
    corridor["agents"] = [{"start": [0, 1], "final": [7, 1]} for _ in corridor["agents"]]
    assert client.post("/v1/scenarios", json=corridor, headers=bearer(token)).status_code == 201
    _, response = _send(
        client,
        token,
        policy_bytes,
        "evaluation",
        {"radius": {"attack": "pgd", "max_epsilon": 0.05, "tolerance": 0.1}, "episodes": 2.0},
    )
    assert response.status_code == 200, response.text
    assert response.json()["request"]["episodes"] == 2
