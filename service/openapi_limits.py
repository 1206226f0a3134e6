"""What the OpenAPI document states beyond the models' own schemas: the attack names (from the
registry, so an attack added there appears here) and this deployment's limits, as enums and
maximums, so that a client (or schemathesis) knows up front every value the server refuses.

The limits are Settings' defaults: the document does not change with the environment it is
exported in, and an operator who changes HARVEST_MAX_* serves a document that is off by that
much (the 422 then names the field and the limit in force)."""

from __future__ import annotations

from typing import Any

from harvest_core.attacks import ATTACK_NAMES
from service.config import Settings

_DEFAULT = {name: field.default for name, field in Settings.model_fields.items()}


def _limit_note(setting: str) -> str:
    return f" (at most {_DEFAULT[setting]:g} by default: HARVEST_{setting.upper()})"


def state_limits(doc: dict[str, Any]) -> None:
    """Add the enums and the deployment limits to `doc`'s component schemas, in place."""
    schemas = doc["components"]["schemas"]
    create = schemas["EvaluationCreate"]["properties"]
    create["attacks"]["items"]["enum"] = list(ATTACK_NAMES)
    for option in create.get("attack_epsilons", {}).get("anyOf", []):
        if option.get("type") == "object":
            option["propertyNames"] = {"enum": list(ATTACK_NAMES)}
    schemas["RadiusSpec"]["properties"]["attack"]["enum"] = [a for a in ATTACK_NAMES if a != "none"]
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
