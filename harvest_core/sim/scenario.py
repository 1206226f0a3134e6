"""Scenario model (SPEC §1): validation that names the bad field, the paper's presets,
canonical JSON and its sha256."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from harvest_core.errors import ScenarioError, UnknownPreset, shown, validation_message
from harvest_core.sim.scenario_families import FAMILY_PRESETS, family_scenario
from harvest_wire.scenario import (
    MAX_DATA,
    MAX_LENGTH,
    MAX_STEPS,
    MIN_LENGTH,
    RATE_RANGE,
    TERMINATIONS,
    Agent,
    Point,
    Scenario,
    Target,
    Termination,
)

__all__ = [
    "MAX_DATA",
    "MAX_LENGTH",
    "MAX_STEPS",
    "MIN_LENGTH",
    "PRESETS",
    "PRESET_PREFIX",
    "RATE_RANGE",
    "TERMINATIONS",
    "Agent",
    "Point",
    "Scenario",
    "Target",
    "Termination",
    "canonical_json",
    "find_preset",
    "load_scenario",
    "parse_scenario",
    "scenario_sha256",
]


def parse_scenario(data: dict[str, Any] | str | bytes) -> Scenario:
    """Validate a scenario given as a dict or JSON text; ScenarioError names the bad field."""
    if isinstance(data, str | bytes):
        try:
            data = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"scenario is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ScenarioError("scenario must be a JSON object")
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ScenarioError(
            f"invalid scenario: {validation_message(exc, 'scenario', shown_errors=5)}",
            loc=first["loc"],
            type=first["type"],
        ) from None


def _paper_scenario(
    name: str, targets: list[tuple[Point, float, float]], agents: list[tuple[Point, Point]]
) -> Scenario:
    return Scenario(
        name=name,
        targets=[Target(position=p, data=d, bandwidth=b, k=0.7) for p, d, b in targets],
        agents=[Agent(start=s, final=f) for s, f in agents],
        height=0.5,
        rho_max=1.0,
        max_steps=100,
        arrive_tol=0.05,
        termination="data",
        bounds=((0.0, 10.0), (0.0, 10.0)),
    )


PRESETS: dict[str, Scenario] = {
    "paper-4-targets": _paper_scenario(
        "paper-4-targets",
        [((3, 1), 5, 0.5), ((7, 1), 6, 1.0), ((7, 5), 3, 1.5), ((7, 7), 3, 2.0)],
        [((0, 1), (7, 9))] * 3,
    ),
    "paper-5-targets": _paper_scenario(
        "paper-5-targets",
        [((3, 1), 5, 0.5), ((6, 7), 6, 1.0), ((8, 2), 3, 1.5), ((1, 6), 4, 2.0), ((3, 9), 4, 2.5)],
        [((0, 0), (9, 6)), ((0, 0), (5, 5)), ((0, 0), (7, 8))],
    ),
    # Larger sensor networks (issue 15), generated from a seed: harvest_core.sim.scenario_families.
    **{name: Scenario.model_validate(family_scenario(*args, name=name)) for name, args in FAMILY_PRESETS.items()},
}

PRESET_PREFIX = "preset:"


def find_preset(ref: str) -> Scenario | None:
    """The preset a `preset:NAME` reference names; None when `ref` is no preset reference
    (an id, a path); UnknownPreset when NAME is no preset."""
    if not ref.startswith(PRESET_PREFIX):
        return None
    name = ref.removeprefix(PRESET_PREFIX)
    if name not in PRESETS:
        raise UnknownPreset(f"unknown preset {shown(name)}; known: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def load_scenario(ref: str) -> Scenario:
    """`preset:NAME` or the path of a scenario JSON file."""
    if (preset := find_preset(ref)) is not None:
        return preset
    path = Path(ref)
    try:
        text = path.read_bytes()
    except OSError as exc:
        hint = f" (the preset is preset:{ref})" if ref in PRESETS and not path.exists() else ""
        raise ScenarioError(f"cannot read scenario file {ref!r}: {exc.strerror or exc}{hint}") from None
    return parse_scenario(text)


def canonical_json(scenario: Scenario) -> str:
    """Sorted keys, no spaces; numbers as floats so 3 and 3.0 hash alike."""
    return json.dumps(scenario.model_dump(mode="json"), sort_keys=True, separators=(",", ":"), allow_nan=False)


def scenario_sha256(scenario: Scenario) -> str:
    return hashlib.sha256(canonical_json(scenario).encode()).hexdigest()
