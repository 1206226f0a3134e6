"""The rules the server enforces that no JSON Schema states: rules between fields (an epsilon
means something only for the attack it goes with), and the content of an uploaded file. Each
operation that has some lists them in the OpenAPI document as `x-harvest-rules`, each with

- `id`: a stable name;
- `rule`: the rule in words (also appended to the operation's description);
- `refusal`: how the server refuses a request that breaks it, a 422 problem document whose
  `detail` matches the regular expression `detail`, or one of whose `errors` has the `field`.

A client (or a fuzzer) can then tell a refusal the document announces from one it does not:
`benchmarks/fuzz_hooks.py` drops exactly the schemathesis "valid data rejected" (ST202)
failures that a listed rule explains, and counts them; any other stays a failure.
tests/service/test_openapi_rules.py sends one request that breaks each rule and checks that
the server's refusal matches the rule's `refusal`, so the two cannot drift apart."""

from __future__ import annotations

import re
from typing import Any

Rule = dict[str, Any]

_EVALUATION_RULES: list[Rule] = [
    {
        "id": "attacks-need-epsilons",
        "rule": "every attack in `attacks` (other than none) has epsilons: `epsilons`, or its own list in "
        "`attack_epsilons`",
        "refusal": {"detail": r"^attacks need at least one epsilon"},
    },
    {
        "id": "epsilons-need-an-attack",
        "rule": "`epsilons` is given only when some attack in `attacks` uses it (has no list of its own)",
        "refusal": {"detail": r"^epsilons given but no attack to run them with"},
    },
    {
        "id": "own-epsilons-of-listed-attacks",
        "rule": "every key of `attack_epsilons` is an attack in `attacks`",
        "refusal": {"detail": r"^attack_epsilons\.[\w-]+: '[\w-]+' is not among the attacks evaluated"},
    },
    {
        "id": "epsilon-means-something",
        "rule": "each epsilon in `epsilons` means something for every attack that uses it (SPEC §6b: delay counts "
        "whole steps >= 1, dropout a probability below 1, environment-* a relative half-width below 1, failure a "
        "fraction in (0, 1])",
        "refusal": {"detail": r"^epsilons\[\d+\]: epsilon .+ of attack '[\w-]+' .+ \(its epsilon is the "},
    },
    {
        "id": "settings-of-listed-attacks",
        "rule": "every key of `attack_settings` is an attack in `attacks` or `radius.attack`",
        "refusal": {"detail": r"^settings given for attacks not evaluated: "},
    },
    {
        "id": "components-of-observation-attacks",
        "rule": "`components` in an attack's settings only for observation attacks, and agent:J only for an agent "
        "the scenario has",
        "refusal": {"detail": r"^attack_settings\.[\w-]+\.components: "},
    },
    {
        "id": "gate-has-a-threshold",
        "rule": "a `gate` sets at least one threshold (non-null), or `preset`",
        "refusal": {"detail": r"^invalid gate: no threshold given"},
    },
    {
        "id": "gate-inputs",
        "rule": "gate.max_optimality_gap needs `reference`: true, gate.max_certified_ect `certify_ect`: true, "
        "gate.max_relative_increase and gate.max_worse_conditions a `baseline`",
        "refusal": {"detail": r"^gate\.max_\w+ (needs the|is relative to a baseline)"},
    },
    {
        "id": "radius-epsilon-means-something",
        "rule": "`radius.max_epsilon` means something for `radius.attack` (delay: whole steps, at least 1)",
        "refusal": {"detail": r"^radius: (for delay, max_epsilon is the longest delay|max_epsilon .+ of attack )"},
    },
]

RULES: dict[tuple[str, str], list[Rule]] = {
    ("/v1/scenarios", "post"): [
        {
            "id": "bounds-ordered",
            "rule": "each axis of `bounds` is [min, max] with min <= max (min = max pins that coordinate)",
            "refusal": {"detail": r"bounds\[[01]\] must be \[min, max\] with min <= max"},
        },
        {
            "id": "agents-inside-bounds",
            "rule": "with `bounds`, every agent's start and final lie inside them",
            "refusal": {"detail": r"agents\[\d+\]\.(start|final) \[.*\] lies outside bounds"},
        },
    ],
    ("/v1/policies", "post"): [
        {
            "id": "file-is-a-policy",
            "rule": "`file` is a policy bundle (SPEC §5: a safetensors file whose manifest and tensors describe one "
            "network, every tensor finite and within range), or, with format onnx, an ONNX graph of such a "
            "network; its bytes are checked on upload",
            "refusal": {"field": "body.file"},
        },
        {
            "id": "action-head-for-onnx",
            "rule": "`action_head` only for an ONNX upload (a bundle names its head in its manifest)",
            "refusal": {"detail": r"^action_head is for ONNX uploads"},
        },
    ],
    ("/v1/evaluations", "post"): _EVALUATION_RULES,
    ("/v1/evaluations/check", "post"): _EVALUATION_RULES,
}


def state_rules(doc: dict[str, Any]) -> None:
    """Add each operation's `x-harvest-rules`, and the rules in words to its description, in place."""
    for (path, method), rules in RULES.items():
        operation = doc["paths"][path][method]
        operation["x-harvest-rules"] = rules
        words = "\n".join(f"- {r['rule']} (`{r['id']}`)" for r in rules)
        operation["description"] = (
            operation.get("description", "") + "\n\nRules between fields or inside a file, which the request "
            "schema cannot state (`x-harvest-rules`; a request that breaks one is a 422):\n" + words
        )


def rule_explaining(rules: list[Rule], status: int, problem: Any) -> str | None:
    """The id of the first rule whose `refusal` is this response (a 422 problem document), or None."""
    if status != 422 or not isinstance(problem, dict):
        return None
    detail = str(problem.get("detail", ""))
    fields = {e.get("field") for e in problem.get("errors") or [] if isinstance(e, dict)}
    for rule in rules:
        refusal = rule["refusal"]
        if "detail" in refusal and re.search(refusal["detail"], detail):
            return str(rule["id"])
        if "field" in refusal and refusal["field"] in fields:
            return str(rule["id"])
    return None
