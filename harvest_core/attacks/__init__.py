"""Registry of attacks. An attack module exposes `ATTACK` (an `Attack`); list it here."""

from __future__ import annotations

from harvest_core.attacks import critic, learned, none, optimal, pgd, uniform
from harvest_core.attacks.base import Attack, AttackContext, Perturbation
from harvest_core.errors import EvaluationError

ATTACKS: dict[str, Attack] = {
    module.ATTACK.name: module.ATTACK for module in (none, uniform, learned, pgd, optimal, critic)
}
ATTACK_NAMES: tuple[str, ...] = tuple(ATTACKS)


def get_attack(name: str) -> Attack:
    if name not in ATTACKS:
        raise EvaluationError(f"unknown attack {name!r}; known: {', '.join(ATTACK_NAMES)}")
    return ATTACKS[name]


__all__ = ["ATTACKS", "ATTACK_NAMES", "Attack", "AttackContext", "Perturbation", "get_attack"]
