"""What the OpenAPI document states beyond the models' own schemas: the attack names (from the
registry, so an attack added there appears here) and this deployment's limits, as enums and
maximums, so that a client (or schemathesis) knows up front every value the server refuses.

The limits are Settings' defaults: the document does not change with the environment it is
exported in, and an operator who changes HARVEST_MAX_* serves a document that is off by that
much (the 422 then names the field and the limit in force)."""

from __future__ import annotations

from typing import Any

from harvest_core.attacks import ATTACK_NAMES, ATTACKS
from harvest_core.attacks.base import EPSILON_SCHEMAS
from harvest_wire.report import MAX_SEED
from service.config import Settings

_DEFAULT = {name: field.default for name, field in Settings.model_fields.items()}


def _limit_note(setting: str) -> str:
    return f" (at most {_DEFAULT[setting]:g} by default: HARVEST_{setting.upper()})"


def _own_epsilons(attack: str) -> dict[str, Any]:
    """An attack's own epsilon list in `attack_epsilons`: what its epsilon means (SPEC §6b), and
    the server's limits (a delay counts whole steps, which HARVEST_MAX_EPSILON does not bound)."""
    item: dict[str, Any] = {"type": "number", **EPSILON_SCHEMAS[ATTACKS[attack].check_epsilon]}
    if attack != "delay" and "exclusiveMaximum" not in item:
        item["maximum"] = min(item.get("maximum", _DEFAULT["max_epsilon"]), _DEFAULT["max_epsilon"])
    return {"type": "array", "items": item, "uniqueItems": True, "maxItems": _DEFAULT["max_epsilons"]}


def state_limits(doc: dict[str, Any]) -> None:
    """Add the enums and the deployment limits to `doc`'s component schemas, in place."""
    schemas = doc["components"]["schemas"]
    create = schemas["EvaluationCreate"]["properties"]
    create["attacks"]["items"]["enum"] = list(ATTACK_NAMES)
    real = [a for a in ATTACK_NAMES if a != "none"]
    for option in create.get("attack_epsilons", {}).get("anyOf", []):
        if option.get("type") == "object":
            option["propertyNames"] = {"enum": real}
            option["properties"] = {name: _own_epsilons(name) for name in real}
            option["additionalProperties"] = False
    for option in create.get("attack_settings", {}).get("anyOf", []):
        if option.get("type") == "object":
            option["propertyNames"] = {"enum": real}
            option["properties"] = {name: ATTACKS[name].settings_model.model_json_schema() for name in real}
            option["additionalProperties"] = False
    schemas["RadiusSpec"]["properties"]["attack"]["enum"] = [a for a in ATTACK_NAMES if a != "none"]
    # exact: as a float, 2**63 - 1 reads as 2**63, a seed the server refuses
    create["seed"]["maximum"] = MAX_SEED
    create["episodes"]["maximum"] = _DEFAULT["max_episodes"]
    create["episodes"]["description"] = "episodes per condition" + _limit_note("max_episodes")
    create["epsilons"]["maxItems"] = min(create["epsilons"]["maxItems"], _DEFAULT["max_epsilons"])
    create["epsilons"]["items"]["maximum"] = _DEFAULT["max_epsilon"]
    create["epsilons"]["description"] += _limit_note("max_epsilons") + "; each" + _limit_note("max_epsilon")
    scenario = schemas["Scenario"]["properties"]
    for field, setting in (("targets", "max_targets"), ("agents", "max_agents")):
        scenario[field]["maxItems"] = _DEFAULT[setting]
        scenario[field]["description"] = scenario[field].get("description", "") + _limit_note(setting)
    scenario["max_steps"]["maximum"] = min(scenario["max_steps"]["maximum"], _DEFAULT["max_steps"])
    scenario["max_steps"]["description"] = scenario["max_steps"].get("description", "") + _limit_note("max_steps")
