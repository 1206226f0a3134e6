"""Errors the core raises for bad input. Each carries one line a person can act on, so the
CLI prints it as is (exit 2) and the service maps it to a 4xx problem+json."""

from pydantic import ValidationError


class HarvestError(Exception):
    """Base of every error harvest_core raises on purpose."""


class ScenarioError(HarvestError):
    """A scenario is malformed or invalid (the message names the field)."""


class BundleError(HarvestError):
    """A policy file is not a valid harvest safetensors bundle."""


class EvaluationError(HarvestError):
    """An evaluation request cannot be run as asked."""


class BudgetViolation(EvaluationError):
    """An attack produced a perturbation larger than its epsilon (SPEC §6)."""


class EvaluationCancelled(HarvestError):
    """The caller asked an evaluation in progress to stop."""


def first_error(exc: ValidationError, default_location: str) -> str:
    """`location: message` of a pydantic error's first problem, plus how many more there are:
    the one line every harvest error message is made of."""
    first = exc.errors()[0]
    where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in first["loc"]).lstrip(".")
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where or default_location}: {first['msg'].removeprefix('Value error, ')}{more}"
