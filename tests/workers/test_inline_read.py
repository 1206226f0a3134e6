"""Database.fetch_one(inline=True): the read a caller on an event loop's thread may make (the
API's GET /v1/evaluations/{id}), which must never wait: where it would, it raises WouldWait and
the caller reads in a thread instead."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.exc import DBAPIError

from harvest_store.db import Database, WouldWait
from service.migrate import upgrade
from tests.workers.job_helpers import make_payload
from workers.store import JobStore


@pytest.fixture
def sqlite_store(tmp_path: Path) -> Iterator[JobStore]:
    """Inline reads are SQLite's (on PostgreSQL they raise WouldWait: the first test)."""
    url = f"sqlite:///{tmp_path / 'jobs.db'}"
    upgrade(url)
    db = Database(url)
    yield JobStore(db)
    db.dispose()


def test_an_inline_read_is_the_pooled_read(store: JobStore) -> None:
    job, _ = store.enqueue(owner="key_a", payload=make_payload(2))
    if store.db.engine.dialect.name != "sqlite":  # a network round trip: never on the loop
        with pytest.raises(WouldWait):
            store.get_with_result_json("key_a", job.id, inline=True)
        return
    assert store.get_with_result_json("key_a", job.id, inline=True) == store.get_with_result_json("key_a", job.id)
    assert store.get_with_result_json("key_b", job.id, inline=True) is None  # per owner, as ever


def test_an_inline_read_does_not_wait_for_its_connection(sqlite_store: JobStore) -> None:
    """Its one connection in use by another thread: WouldWait at once, not a wait for it."""
    store = sqlite_store
    job, _ = store.enqueue(owner="key_a", payload=make_payload(2))
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with store.db._inline_lock:  # as a read in flight on another thread holds it
            held.set()
            release.wait()

    thread = threading.Thread(target=hold)
    thread.start()
    held.wait()
    try:
        with pytest.raises(WouldWait):
            store.get_with_result_json("key_a", job.id, inline=True)
    finally:
        release.set()
        thread.join()
    assert store.get_with_result_json("key_a", job.id, inline=True) is not None


def test_an_inline_read_hands_a_busy_database_to_a_thread(
    sqlite_store: JobStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SQLite busy or locked past INLINE_BUSY_MS (in WAL mode a reader meets that only while a
    connection recovers or resets the WAL, which a test cannot stage reliably: the driver's error
    is raised here): WouldWait; any other error is raised as it is, and the next read starts on a
    fresh connection."""
    store = sqlite_store
    job, _ = store.enqueue(owner="key_a", payload=make_payload(2))
    real = store.db._fetch_one_on

    def failing(code: int, message: str) -> Callable[..., Any]:
        def fetch(*args: Any) -> Any:
            error = sqlite3.OperationalError(message)
            error.sqlite_errorcode = code  # as sqlite3 sets it
            raise DBAPIError.instance("SELECT", (), error, sqlite3.Error)

        return fetch

    for code in (5, 6, 261):  # SQLITE_BUSY, SQLITE_LOCKED, SQLITE_BUSY_RECOVERY
        monkeypatch.setattr(store.db, "_fetch_one_on", failing(code, "database is locked"))
        with pytest.raises(WouldWait):
            store.get_with_result_json("key_a", job.id, inline=True)
    monkeypatch.setattr(store.db, "_fetch_one_on", failing(11, "database disk image is malformed"))
    with pytest.raises(DBAPIError):
        store.get_with_result_json("key_a", job.id, inline=True)
    assert store.db._inline_conn is None
    monkeypatch.setattr(store.db, "_fetch_one_on", real)
    assert store.get_with_result_json("key_a", job.id, inline=True) is not None


def test_dispose_during_an_inline_read_on_its_thread_does_not_wait_for_itself(sqlite_store: JobStore) -> None:
    """The garbage collector may run an app's cleanup (Database.dispose) on the thread of an
    inline read in flight: dispose does not wait for the read (a deadlock), and a later read
    opens a fresh connection."""
    store = sqlite_store
    job, _ = store.enqueue(owner="key_a", payload=make_payload(2))
    db = store.db
    real = db._fetch_one_on

    def disposing(conn: Any, query: Any, params: dict[str, Any]) -> Any:
        db.dispose()
        return real(conn, query, params)

    db._fetch_one_on = disposing  # type: ignore[method-assign]
    try:
        store.get_with_result_json("key_a", job.id, inline=True)
    except Exception:  # noqa: S110 - the read's connection was closed under it: an error, not a hang
        pass
    finally:
        del db._fetch_one_on
    assert db._inline_conn is None
    assert store.get_with_result_json("key_a", job.id, inline=True) is not None
