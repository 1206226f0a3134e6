"""Alembic environment: connects through harvest_store.db (the same engine settings the app uses)."""

from __future__ import annotations

from alembic import context
from sqlalchemy import text

from harvest_store.db import Database
from service.tables import metadata

# Migrations of different processes must not interleave (serve, a worker and `harvest db
# upgrade` may start together). The key is arbitrary but fixed.
_PG_LOCK_KEY = 0x4841525654  # "HARVT"


def run_migrations_online() -> None:
    db = Database(context.config.get_main_option("sqlalchemy.url"), pool_size=1)
    try:
        # A write transaction: on SQLite BEGIN IMMEDIATE, which is the lock; the version table
        # is read inside it, so a second process waits, then finds nothing left to do.
        with db.write() as conn:
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
            context.configure(
                connection=conn,
                target_metadata=metadata,
                transactional_ddl=True,
                render_as_batch=conn.dialect.name == "sqlite",
                compare_type=True,
            )
            with context.begin_transaction():
                context.run_migrations()
    finally:
        db.dispose()


if context.is_offline_mode():
    raise SystemExit("harvest migrations run online only (harvest db upgrade)")
run_migrations_online()
