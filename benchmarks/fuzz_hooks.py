"""schemathesis hooks for the fuzz campaign (benchmarks/fuzz_campaign.py): a "valid data
rejected" failure (ST202) is dropped exactly when the server's refusal is one that the
operation's `x-harvest-rules` announce (service/openapi_rules.py: rules between fields or inside
a file, which JSON Schema cannot state). Every other ST202 stays a failure. Each drop is counted
by rule in the file named by HARVEST_FUZZ_RULES_LOG (one JSON line per drop), so the campaign
reports how many refusals each rule explained.

    SCHEMATHESIS_HOOKS=fuzz_hooks PYTHONPATH=benchmarks:. schemathesis run ...
"""

from __future__ import annotations

import json
import os
from typing import Any

import schemathesis

from service.openapi_rules import rule_explaining


@schemathesis.hook
def filter_failure(context: Any, failure: Any, case: Any, response: Any) -> bool:
    """False (drop) for an ST202 whose refusal a listed rule explains; True for any other failure."""
    if type(failure).__name__ != "RejectedPositiveData":
        return True
    rules = (case.operation.definition.raw or {}).get("x-harvest-rules") or []
    try:
        problem = response.json()
    except ValueError:
        return True
    rule = rule_explaining(rules, response.status_code, problem)
    if rule is None:
        return True
    log = os.environ.get("HARVEST_FUZZ_RULES_LOG")
    if log:
        with open(log, "a", encoding="utf-8") as out:
            out.write(json.dumps({"operation": f"{case.method} {case.path}", "rule": rule}) + "\n")
    return False
