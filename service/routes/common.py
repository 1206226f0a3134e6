"""Small things several routers share: id checks, page sizes, Location headers."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import Query

from service.errors import Problem, field_error

_ID = re.compile(r"[a-z]{2,4}_[0-9a-f]{24}")

Limit = Annotated[int, Query(ge=1, le=200, description="page size")]
Cursor = Annotated[str | None, Query(max_length=64, description="next_cursor of the previous page")]


def well_formed(resource_id: str) -> bool:
    """Ids are ours (prefix_ + 24 hex digits): anything else cannot exist, so it is a 404
    without a query (and nothing odd, such as a NUL, ever reaches the database)."""
    return _ID.fullmatch(resource_id) is not None


def not_found(kind: str, resource_id: str) -> Problem:
    shown = resource_id if len(resource_id) <= 64 else resource_id[:61] + "..."
    return Problem(404, f"no {kind} {shown!r} for this API key")


def check_cursor(cursor: str | None) -> str | None:
    if cursor is not None and not well_formed(cursor):
        raise Problem(422, "cursor is not one this API returned", errors=[field_error(["query", "cursor"], "malformed cursor")])
    return cursor
