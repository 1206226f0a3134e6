"""ORM sessions over workers.db transactions: a session per operation, never per request, so
that no transaction (and on SQLite no write lock) is held while a request uploads or waits."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy.orm import Session

from workers.db import Database


@contextmanager
def session(db: Database, *, write: bool = False) -> Iterator[Session]:
    """Commits on a clean exit (through the enclosing transaction), rolls back on an error."""
    with db.write() if write else db.read() as conn, Session(bind=conn, expire_on_commit=False) as s:
        yield s
        s.flush()
