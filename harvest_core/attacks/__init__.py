"""Registry of attacks. An attack module exposes `ATTACK` (an `Attack`); list it here."""

from __future__ import annotations

from harvest_core.attacks import (
    action_optimal,
    action_uniform,
    critic,
    delay,
    dropout,
    environment_uniform,
    environment_worst,
    failure,
    learned,
    none,
    optimal,
    pgd,
    uniform,
)
from harvest_core.attacks.base import Attack, AttackContext, Disruption, Perturbation, disruption_of
from harvest_core.errors import EvaluationError

# Observation attacks (SPEC §6), then the disruptions of SPEC §6b.
ATTACKS: dict[str, Attack] = {
    module.ATTACK.name: module.ATTACK
    for module in (
        none,
        uniform,
        learned,
        pgd,
        optimal,
        critic,
        action_uniform,
        action_optimal,
        delay,
        dropout,
        environment_uniform,
        environment_worst,
        failure,
    )
}
ATTACK_NAMES: tuple[str, ...] = tuple(ATTACKS)


def get_attack(name: str) -> Attack:
    if name not in ATTACKS:
        raise EvaluationError(f"unknown attack {name!r}; known: {', '.join(ATTACK_NAMES)}")
    return ATTACKS[name]


__all__ = [
    "ATTACKS",
    "ATTACK_NAMES",
    "Attack",
    "AttackContext",
    "Disruption",
    "Perturbation",
    "disruption_of",
    "get_attack",
]
