"""The service's own tables, in SQLAlchemy Core like the queue's (harvest_store.tables), on the same
MetaData, so that one Alembic history creates them and the queue's tables together. Every
resource row has an owner: the id of the API key that created it, and every query filters on it."""

from __future__ import annotations

from typing import Any

from sqlalchemy import JSON, Column, Float, ForeignKey, Index, Integer, Row, String, Table, UniqueConstraint, insert

from harvest_store.db import Database
from harvest_store.tables import metadata

__all__ = ["api_keys", "insert_row", "metadata", "policies", "scenarios", "ui_sessions"]

# A bearer token, stored as its sha256 only (service.auth). The key's id is the owner of what it creates.
api_keys = Table(
    "api_keys",
    metadata,
    Column("id", String(40), primary_key=True),
    Column("name", String(200), nullable=False),
    Column("token_sha256", String(64), nullable=False, unique=True),
    Column("prefix", String(16), nullable=False),  # first characters, to recognise a key in a list
    Column("created_at", Float, nullable=False),
    Column("revoked_at", Float, nullable=True),
)

scenarios = Table(
    "scenarios",
    metadata,
    Column("id", String(40), primary_key=True),
    Column("owner", String(40), ForeignKey("api_keys.id"), nullable=False),
    Column("sha256", String(64), nullable=False),
    Column("body", JSON, nullable=False),  # the validated scenario, model_dump(mode="json")
    Column("created_at", Float, nullable=False),
    Index(None, "owner", "id"),
)

policies = Table(
    "policies",
    metadata,
    Column("id", String(40), primary_key=True),
    Column("owner", String(40), ForeignKey("api_keys.id"), nullable=False),
    Column("sha256", String(64), nullable=False),  # also the name of its blob (harvest_store.blobs)
    Column("size_bytes", Integer, nullable=False),
    Column("filename", String(255), nullable=True),
    Column("manifest", JSON, nullable=False),
    Column("created_at", Float, nullable=False),
    # Tags set at upload (harvest_wire.policy.tag_problem); one version of a name per owner.
    Column("name", String(100), nullable=True),
    Column("version", String(64), nullable=True),
    Index(None, "owner", "id"),
    Index(None, "owner", "name", "id"),  # ?name= and the history page
    UniqueConstraint("owner", "name", "version"),
)

# A dashboard sign-in (service.ui.session): the sha256 of the cookie's random token, never the
# token. Deleted at sign-out; rows past expires_at are dead and deleted at the next sign-in.
ui_sessions = Table(
    "ui_sessions",
    metadata,
    Column("id", String(64), primary_key=True),
    Column("owner", String(40), ForeignKey("api_keys.id"), nullable=False),
    Column("created_at", Float, nullable=False),
    Column("expires_at", Float, nullable=False),
    Index(None, "expires_at"),
)


def insert_row(db: Database, table: Table, values: dict[str, Any]) -> Row[Any]:
    """Add one row and return it as the database stored it: the same Row a read returns, so
    that a route renders what it created and what it found through one function."""
    with db.write() as conn:
        return conn.execute(insert(table).values(values).returning(*table.c)).one()
