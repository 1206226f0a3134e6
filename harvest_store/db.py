"""Engine creation shared by the service and the workers, and the database clock.

SQLite: WAL (readers never block the writer), a busy timeout (a writer waits for the lock instead
of failing with "database is locked"), and `BEGIN IMMEDIATE` for write transactions, so that a
transaction takes the write lock up front instead of upgrading a read lock midway, which SQLite
can only refuse (with "database is locked", whatever the busy timeout). PostgreSQL goes through psycopg 3 (`postgresql+psycopg://`).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Engine, Float, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.sql.functions import FunctionElement

_WRITE = "harvest_write"
# fetch_one(inline=True) waits at most this long for SQLite's lock (in WAL mode a reader meets one
# only while a connection recovers or resets the WAL), then hands the read to a thread.
INLINE_BUSY_MS = 20
SQLITE_BUSY, SQLITE_LOCKED = 5, 6  # primary result codes (the low byte of extended ones)


class WouldWait(Exception):
    """Database.fetch_one(inline=True) could not read without waiting: read in a thread."""


class DatabaseConfigError(ValueError):
    """The database URL names a backend harvest does not support."""


class JSONText(str):
    """Text that is JSON already: a JSON column stores it as it is (the engines' json_serializer,
    `_json_dumps`) instead of as a JSON string, so a reader of the column's text gets these
    bytes back (a report as `Report` serialised it: workers.store.JobStore.finish)."""


def _json_dumps(value: Any) -> str:
    return str(value) if isinstance(value, JSONText) else json.dumps(value)


def redact_url(url: str) -> str:
    """The database URL as it may be logged or printed: any password replaced by ***."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not a URL: show nothing of it, it may hold a secret
        return "<unparsable database URL>"


def make_engine(url: str, *, busy_timeout_s: float = 30.0, pool_size: int = 20) -> Engine:
    """An engine for `sqlite:///PATH` or `postgresql+psycopg://...`; connects lazily."""
    try:
        parsed = make_url(url)
    except Exception as exc:  # sqlalchemy raises ArgumentError with a long message
        raise DatabaseConfigError(f"HARVEST_DATABASE_URL is not a database URL: {url!r}") from exc
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        if parsed.database and parsed.database != ":memory:" and not parsed.database.startswith("file:"):
            # SQLite creates the file but not its folder; `sqlite:///./state/harvest.db` should work.
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        return _sqlite_engine(url, busy_timeout_s, pool_size)
    if backend == "postgresql":
        if parsed.get_driver_name() != "psycopg":
            raise DatabaseConfigError("use a postgresql+psycopg:// URL (psycopg 3) for PostgreSQL")
        return create_engine(
            url, pool_size=pool_size, max_overflow=pool_size, pool_pre_ping=True, json_serializer=_json_dumps
        )
    raise DatabaseConfigError(f"unsupported database {backend!r}: use sqlite:/// or postgresql+psycopg://")


def _sqlite_engine(url: str, busy_timeout_s: float, pool_size: int) -> Engine:
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": busy_timeout_s},
        pool_size=pool_size,
        max_overflow=pool_size,
        json_serializer=_json_dumps,
    )
    busy_ms = int(busy_timeout_s * 1000)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # Autocommit at the driver level: pysqlite's own implicit BEGIN would defeat the
        # BEGIN IMMEDIATE below.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={busy_ms}")
        # NORMAL in WAL mode is durable across process crashes (not power loss), which is what
        # "an accepted job is never lost when the API dies" needs.
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        # Writes take the lock up front. Reads send no BEGIN at all: each statement is then its
        # own snapshot, which is all a single-statement read needs (every read here is one),
        # and it saves a round trip on the hottest path (polling a job).
        if conn.get_execution_options().get(_WRITE):
            conn.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


class Database:
    """An engine and the two kinds of transaction harvest uses."""

    def __init__(self, url: str, *, busy_timeout_s: float = 30.0, pool_size: int = 20) -> None:
        self.url = url
        self.engine = make_engine(url, busy_timeout_s=busy_timeout_s, pool_size=pool_size)
        # Same pool; the option only changes how SQLite begins (BEGIN IMMEDIATE).
        self._write_engine = self.engine.execution_options(**{_WRITE: True})
        self._compiled_queries: dict[int, tuple[Any, tuple[str, list[str], tuple[str, ...] | None]]] = {}
        # Reentrant: dispose() may run on a thread whose inline read it interrupts (a lifespan's
        # cleanup run by the garbage collector mid-read), and must not wait for itself there.
        self._inline_lock = threading.RLock()
        self._inline_conn: Any = None  # fetch_one(inline=True)'s connection, opened at its first use

    @contextmanager
    def write(self) -> Iterator[Connection]:
        """A transaction that may write: takes SQLite's write lock at BEGIN; commits on exit."""
        with self._write_engine.begin() as conn:
            yield conn

    @contextmanager
    def read(self) -> Iterator[Connection]:
        """For reads (never blocks writers in WAL mode). On SQLite a snapshot per statement, on
        PostgreSQL a READ COMMITTED transaction: keep each read to one statement."""
        with self.engine.connect() as conn, conn.begin():
            yield conn

    def fetch_one(self, query: Any, params: dict[str, Any], *, inline: bool = False) -> dict[str, Any] | None:
        """One row of a one-statement read, as {column name: the driver's value}, through the
        DB-API cursor: under a third of what the same read costs through Connection.execute
        (result processing, the transaction's events), for the most polled query (JobStore.get). The
        values are the driver's own (sqlite3 gives 0/1 for booleans, text for JSON): the caller
        decodes; `query` is compiled once per dialect and cached on this object.

        `inline`: for a caller on an event loop's thread, which must never wait (every other
        request on the loop would wait with it). SQLite only: a read of a local file, on the one
        connection kept for such reads (no pool checkout after the first), whose busy timeout is
        INLINE_BUSY_MS instead of the writers' seconds. Raises WouldWait where it cannot read so
        (another backend, the connection in use by another thread, the database busy): the
        caller then reads through the pool in a thread."""
        if not inline:
            conn = self.engine.raw_connection()  # from the pool: its reset on return ends the transaction
            try:
                return self._fetch_one_on(conn, query, params)
            finally:
                conn.close()
        if self.engine.dialect.name != "sqlite" or not self._inline_lock.acquire(blocking=False):
            raise WouldWait
        try:
            conn = self._inline_conn
            if conn is None:
                conn = self.engine.raw_connection()  # kept checked out (the pool has 2 x pool_size)
                cursor = conn.cursor()
                cursor.execute(f"PRAGMA busy_timeout={INLINE_BUSY_MS}")
                cursor.close()
                self._inline_conn = conn
            try:
                return self._fetch_one_on(conn, query, params)
            except DBAPIError as exc:
                if getattr(exc.orig, "sqlite_errorcode", 0) & 0xFF in (SQLITE_BUSY, SQLITE_LOCKED):
                    raise WouldWait from exc
                self._drop_inline(conn)  # whatever went wrong, the next inline read starts afresh
                raise
        finally:
            self._inline_lock.release()

    def _drop_inline(self, conn: Any) -> None:
        if self._inline_conn is conn:
            self._inline_conn = None
        conn.invalidate()  # closed, not returned: its busy timeout is not the pool's
        conn.close()

    def _fetch_one_on(self, conn: Any, query: Any, params: dict[str, Any]) -> dict[str, Any] | None:
        sql, names, order = self._compiled(query)
        dialect = self.engine.dialect
        cursor = conn.cursor()
        try:
            bound = tuple(params[k] for k in order) if order is not None else params
            cursor.execute(sql, bound)
            row = cursor.fetchone()
        except dialect.loaded_dbapi.Error as exc:
            # As Connection.execute would: a lost connection leaves the pool, and callers see
            # SQLAlchemy's exceptions (the worker and the service catch those), not the driver's.
            if dialect.is_disconnect(exc, conn.dbapi_connection, cursor):
                conn.invalidate(exc)
            raise DBAPIError.instance(sql, bound, exc, dialect.loaded_dbapi.Error) from exc
        finally:
            cursor.close()  # also ends the statement's read snapshot (autocommit: no transaction)
        return None if row is None else dict(zip(names, row, strict=True))

    def _compiled(self, query: Any) -> tuple[str, list[str], tuple[str, ...] | None]:
        found = self._compiled_queries.get(id(query))
        if found is None or found[0] is not query:
            compiled = query.compile(dialect=self.engine.dialect)
            order = tuple(compiled.positiontup) if compiled.positional else None
            found = (query, (compiled.string, [c.name for c in query.selected_columns], order))
            self._compiled_queries[id(query)] = found
        return found[1]

    def ping(self) -> None:
        with self.read() as conn:
            conn.exec_driver_sql("SELECT 1")

    def dispose(self) -> None:
        with self._inline_lock:
            if self._inline_conn is not None:
                self._drop_inline(self._inline_conn)
        self.engine.dispose()


class epoch_now(FunctionElement[float]):
    """The database's clock in seconds since the epoch.

    Leases are compared against one clock, the database's, so workers on machines whose clocks
    disagree still agree on when a lease has expired."""

    type = Float()
    inherit_cache = True


@compiles(epoch_now, "sqlite")
def _epoch_now_sqlite(_element: epoch_now, _compiler: Any, **_kw: Any) -> str:
    # julianday('now') carries milliseconds; unixepoch('subsec') needs SQLite 3.42.
    return "((julianday('now') - 2440587.5) * 86400.0)"


@compiles(epoch_now, "postgresql")
def _epoch_now_postgresql(_element: epoch_now, _compiler: Any, **_kw: Any) -> str:
    return "CAST(EXTRACT(EPOCH FROM clock_timestamp()) AS DOUBLE PRECISION)"
