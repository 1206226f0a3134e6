"""Small things several routers share: id checks, page sizes and cursor pagination, how an id
is quoted back in a message."""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Protocol, TypeVar

from fastapi import Query
from sqlalchemy import ColumnElement, Row, Table, select

from harvest_core.errors import shown
from harvest_store.db import Database
from harvest_store.ids import ID_PATTERN
from service.errors import Problem

_ID = re.compile(ID_PATTERN)

Limit = Annotated[int, Query(ge=1, le=200, description="page size")]
# The pattern is in the OpenAPI document, so a client can tell a malformed cursor up front.
Cursor = Annotated[
    str | None, Query(max_length=64, pattern=ID_PATTERN, description="next_cursor of the previous page (an id)")
]


class _HasId(Protocol):
    @property
    def id(self) -> str: ...


R = TypeVar("R", bound=_HasId)


def well_formed(resource_id: str) -> bool:
    """Ids are ours (harvest_store.ids.sortable_id): anything else cannot exist, so it is a 404
    without a query (and nothing odd, such as a NUL, ever reaches the database)."""
    return _ID.fullmatch(resource_id) is not None


def not_found(kind: str, resource_id: str) -> Problem:
    return Problem(404, f"no {kind} {shown(resource_id)} for this API key")


def paginate(
    fetch: Callable[[str | None, int], Sequence[R]], limit: int, cursor: str | None
) -> tuple[list[R], str | None]:
    """One page of a newest-first list, and the cursor of the next page (None on the last).

    `fetch(before, n)` returns at most n rows, newest first, whose ids (time-sortable) are
    below `before` (all rows when None). One row more than the page is asked for, to learn
    whether another page follows without a count."""
    rows = list(fetch(cursor, limit + 1))  # the cursor's form was checked with the query (Cursor)
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (rows[-1].id if more else None)


def owned_rows(
    db: Database, table: Table, owner: str, *where: ColumnElement[bool]
) -> Callable[[str | None, int], list[Row[Any]]]:
    """A `paginate` fetch over the rows of one owner in `table` (service.tables: columns `id`,
    `owner`), narrowed by the conditions `where` (e.g. `policies.c.name == "ppo"`)."""

    def fetch(before: str | None, n: int) -> list[Row[Any]]:
        query = select(table).where(table.c.owner == owner, *where)
        if before is not None:
            query = query.where(table.c.id < before)
        with db.read() as conn:
            return list(conn.execute(query.order_by(table.c.id.desc()).limit(n)))

    return fetch


def find_owned(db: Database, table: Table, owner: str, row_id: str) -> Row[Any] | None:
    """The row of `table` with this id if `owner` owns it; None otherwise (the caller's 404),
    so that another owner's resource and a missing one look alike."""
    if not well_formed(row_id):
        return None
    with db.read() as conn:
        return conn.execute(select(table).where(table.c.owner == owner, table.c.id == row_id)).first()
