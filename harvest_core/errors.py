"""Errors the core raises for bad input. Each carries one line a person can act on, so the
CLI prints it as is (exit 2) and the service maps it to a 4xx problem+json; and the path of
the field it is about (`loc`), so the service names that field without re-checking it."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from harvest_wire.scenario import json_integers

Loc = tuple[str | int, ...]
SHOWN_CHARS = 64


class HarvestError(Exception):
    """Base of every error harvest_core raises on purpose.

    `loc` is the path of the offending field within the input the raising function was given
    (("gate", "max_ect"), ("attacks", 1)); () when the error is about the input as a whole.
    `type` is a machine-readable kind, pydantic's where pydantic found the problem."""

    def __init__(self, message: str, *, loc: Sequence[str | int] = (), type: str = "value_error") -> None:
        super().__init__(message)
        self.loc: Loc = tuple(loc)
        self.type = type


class ScenarioError(HarvestError):
    """A scenario is malformed or invalid (the message names the field)."""


class UnknownPreset(ScenarioError):
    """`preset:NAME` names no preset (the service answers 404: a missing resource)."""


class BundleError(HarvestError):
    """A policy file is not a valid harvest safetensors bundle."""


class EvaluationError(HarvestError):
    """An evaluation request cannot be run as asked."""


class BudgetViolation(EvaluationError):
    """An attack produced a perturbation larger than its epsilon (SPEC §6)."""


class EvaluationCancelled(HarvestError):
    """The caller asked an evaluation in progress to stop."""


def location(loc: Sequence[str | int]) -> str:
    """A field path as one string, e.g. ("targets", 0, "k") -> "targets[0].k": the one
    rendering every message (the core's, the CLI's, the service's) uses."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def shown(text: str) -> str:
    """A user-supplied name as a message quotes it: repr'd, cut to SHOWN_CHARS."""
    return repr(text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "...")


def _problem(item: dict, default_location: str) -> str:
    return f"{location(item['loc']) or default_location}: {item['msg'].removeprefix('Value error, ')}"


def validation_message(exc: ValidationError, default_location: str, shown_errors: int = 1) -> str:
    """`location: message` of a pydantic error's first problems, plus how many more there
    are: the one line every harvest error message is made of."""
    errors = exc.errors()
    more = len(errors) - shown_errors
    return "; ".join(_problem(e, default_location) for e in errors[:shown_errors]) + (
        f" (and {more} more)" if more > 0 else ""
    )


def first_error(exc: ValidationError, default_location: str) -> str:
    """`location: message` of a pydantic error's first problem, plus how many more there are."""
    return validation_message(exc, default_location)


def invalid(exc: ValidationError, error: type[HarvestError], what: str, default_location: str) -> HarvestError:
    """`error` for a pydantic ValidationError: "`what`: location: message" of its first
    problem, and that problem's location and type."""
    first = exc.errors()[0]
    return error(f"{what}: {first_error(exc, default_location)}", loc=first["loc"], type=first["type"])


Settings = TypeVar("Settings", bound=BaseModel)


def settings_object(data: Any, model: type[Settings], name: str, shape: str) -> Settings:
    """`data`, a request's JSON object (a gate, a radius), validated as `model`; else an
    EvaluationError: "`name` must be a JSON object `shape`" for anything but an object, and
    "invalid `name`: location: message" naming the field (and, for an unknown one, the known
    fields) otherwise. A `model` instance is taken as it is."""
    if isinstance(data, model):
        return data
    if not isinstance(data, dict):
        raise EvaluationError(f"{name} must be a JSON object {shape}, got {type(data).__name__}", type="dict_type")
    try:
        return model.model_validate(json_integers(data, model))
    except ValidationError as exc:
        first = exc.errors()[0]
        hint = f" (known fields: {', '.join(model.model_fields)})" if first["type"] == "extra_forbidden" else ""
        raise EvaluationError(
            f"invalid {name}: {first_error(exc, name)}{hint}", loc=first["loc"], type=first["type"]
        ) from None


@contextmanager
def errors_at(*loc: str | int) -> Iterator[None]:
    """HarvestErrors raised inside are about the field at `loc` (their own `loc` below it)."""
    try:
        yield
    except HarvestError as exc:
        exc.loc = (*loc, *exc.loc)
        raise
