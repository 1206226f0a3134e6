"""The dashboard's evaluation form as the JSON body the API takes (the API then validates it)."""

from __future__ import annotations

import json
from typing import Any


def _number(fields: dict[str, Any], name: str) -> float | None:
    text = str(fields.get(name, "")).strip()
    return float(text) if text else None  # blank: off


def attack_epsilons_of(text: str) -> dict[str, list[float]]:
    """The form's "delay: 1 2; failure: 0.5" as the API's attack_epsilons (ValueError when malformed)."""
    own: dict[str, list[float]] = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, colon, values = part.partition(":")
        if not colon or not name.strip():
            raise ValueError(f"attack epsilons: {part!r} is not NAME: E E ... (e.g. delay: 1 2; failure: 0.5)")
        own[name.strip()] = [float(e) for e in values.replace(",", " ").split()]
    return own


def request_body(fields: dict[str, Any]) -> dict[str, Any]:
    """The form as the JSON body the API takes (ValueError for a number or JSON that is not one)."""
    body: dict[str, Any] = {
        "scenario": fields.get("scenario", ""),
        "policy": fields.get("policy", ""),
        "attacks": fields["attacks"],
        "epsilons": [float(e) for e in fields.get("epsilons", "").replace(",", " ").split()],
        "episodes": int(fields.get("episodes") or 100),
        "seed": int(fields.get("seed") or 0),
        "reference": fields.get("reference") == "on",
    }
    if text := str(fields.get("attack_settings", "")).strip():
        try:
            body["attack_settings"] = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f'attack settings are not JSON ({exc}); e.g. {{"pgd": {{"steps": 20}}}}') from None
    if attack := str(fields.get("radius_attack", "")).strip():
        radius: dict[str, Any] = {"attack": attack}
        for name in ("max_epsilon", "tolerance", "max_shift"):
            if (value := _number(fields, f"radius_{name}")) is not None:
                radius[name] = value
        body["radius"] = radius
    own = attack_epsilons_of(fields.get("attack_epsilons", ""))
    if own:
        body["attack_epsilons"] = own
    if fields.get("gate") == "on":
        gate: dict[str, Any] = {"use_ci_bound": fields.get("use_ci_bound") == "on"}
        for name in (
            "max_degradation",
            "min_completion_rate",
            "max_ect",
            "max_optimality_gap",
            "max_certified_action_shift",
        ):
            if (value := _number(fields, name)) is not None:
                gate[name] = value
        body["gate"] = gate
    return body
