"""The committed OpenAPI document is the app's; operationIds are stable; building the app
touches nothing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from service import export_openapi
from service.main import create_app

REPO = Path(__file__).resolve().parents[2]

OPERATIONS = {
    "healthz",
    "readyz",
    "metrics",
    "list_presets",
    "get_preset",
    "create_scenario",
    "list_scenarios",
    "get_scenario",
    "upload_policy",
    "list_policies",
    "get_policy",
    "create_evaluation",
    "check_evaluation",
    "list_evaluations",
    "get_evaluation",
    "cancel_evaluation",
    "get_evaluation_junit",
    "get_evaluation_episodes",
}


def test_committed_document_matches_the_app() -> None:
    committed = json.loads((REPO / "openapi" / "openapi.json").read_text())
    assert committed == create_app().openapi(), (
        "openapi/openapi.json has drifted: run `python -m service.export_openapi`"
    )


def test_operation_ids_are_the_route_names() -> None:
    doc = create_app().openapi()
    ids = [op["operationId"] for path in doc["paths"].values() for op in path.values()]
    assert sorted(ids) == sorted(OPERATIONS)


def test_errors_are_documented_as_problems() -> None:
    doc = create_app().openapi()
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for status, response in op["responses"].items():
                if status.startswith(("4", "5")):
                    assert list(response["content"]) == ["application/problem+json"], (method, path, status)
            if path.startswith("/v1"):
                assert op.get("security") == [{"HTTPBearer": []}], (method, path)


def test_create_app_without_arguments_touches_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for name in [n for n in os.environ if n.startswith("HARVEST_")]:
        monkeypatch.delenv(name)
    create_app().openapi()
    assert list(tmp_path.iterdir()) == []  # no harvest.db, no harvest-data


def test_export_and_check(tmp_path: Path) -> None:
    out = tmp_path / "openapi.json"
    assert export_openapi.main(["--check", "--out", str(out)]) == 1  # missing
    assert export_openapi.main(["--out", str(out)]) == 0
    assert export_openapi.main(["--check", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    doc["info"]["version"] = "0"
    out.write_text(json.dumps(doc))
    assert export_openapi.main(["--check", "--out", str(out)]) == 1


def test_rules_the_server_enforces_are_in_the_document() -> None:
    """Issue 12, defect 9: the cursor's form, bounds min <= max, attack settings only for the
    attacks asked for, the multipart field count, unique attacks and epsilons."""
    doc = create_app().openapi()
    schemas = doc["components"]["schemas"]
    cursor = next(p for p in doc["paths"]["/v1/evaluations"]["get"]["parameters"] if p["name"] == "cursor")
    assert any(s.get("pattern") == "^[a-z]{2,4}_[0-9a-f]{24}$" for s in cursor["schema"]["anyOf"])
    assert "min <= max" in schemas["Scenario"]["properties"]["bounds"]["description"]
    create = schemas["EvaluationCreate"]["properties"]
    assert "only for attacks listed in `attacks`" in create["attack_settings"]["description"]
    assert create["attacks"]["uniqueItems"] and create["epsilons"]["uniqueItems"]
    assert "above -1" in create["gate"]["description"]
    form = doc["paths"]["/v1/policies"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["maxProperties"] == 8
    assert "415" in doc["paths"]["/v1/evaluations"]["post"]["responses"]


def test_each_attacks_own_epsilons_are_stated_as_the_server_checks_them() -> None:
    """attack_epsilons in the document: per attack, the domain of its epsilon (SPEC §6b) and the
    server's limit; the largest value the schema allows is accepted, and the next one refused
    (a schema-allowed epsilon refused was schemathesis' ST202)."""
    import math

    from harvest_core.errors import EvaluationError
    from harvest_core.evaluation.request import plan_conditions

    doc = create_app().openapi()
    create = doc["components"]["schemas"]["EvaluationCreate"]["properties"]
    own = next(o for o in create["attack_epsilons"]["anyOf"] if o.get("type") == "object")
    assert "none" not in own["properties"] and own["additionalProperties"] is False
    for attack, schema in own["properties"].items():
        item = schema["items"]
        if "exclusiveMaximum" in item:
            top, beyond = math.nextafter(item["exclusiveMaximum"], 0), item["exclusiveMaximum"]
        else:
            top, beyond = item["maximum"], item["maximum"] + 1
        plan_conditions([attack], [], {attack: [top]})
        limit = 1.0 if attack != "delay" else None  # HARVEST_MAX_EPSILON's default, checked by the route
        if limit is None or beyond <= limit:
            with pytest.raises(EvaluationError):
                plan_conditions([attack], [], {attack: [beyond]})
        else:
            assert beyond > limit
    settings = next(o for o in create["attack_settings"]["anyOf"] if o.get("type") == "object")
    assert settings["properties"]["pgd"]["properties"]["steps"]["type"] == "integer"
