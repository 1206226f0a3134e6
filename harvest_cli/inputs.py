"""How commands read their inputs: a JSON file (or stdin), inline JSON or @FILE, and the
--scenario option's help that every command taking a scenario shows."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError

SCENARIO_HELP = "a scenario JSON file, or preset:NAME (see `harvest presets`)"


def read_json(path: str, what: str) -> Any:
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise HarvestError(f"cannot read {what} {path!r}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise HarvestError(f"{what} {path!r} is not UTF-8 text (JSON expected)") from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise HarvestError(f"{what} {path!r} is not valid JSON: {exc}") from None


def json_arg(value: str, what: str) -> Any:
    """Inline JSON, or @FILE / a path to a JSON file."""
    text = value.strip()
    if text.startswith(("{", "[")):
        try:
            return json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise HarvestError(f"{what} is not valid JSON: {exc}") from None
    path = text.removeprefix("@")
    if path != "-" and not Path(path).is_file():
        raise HarvestError(
            f"{what} {value!r} is neither inline JSON (an object starts with '{{') nor a file that exists"
        )
    return read_json(path, what)
