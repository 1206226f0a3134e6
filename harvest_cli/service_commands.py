"""`harvest serve | worker | apikey | db`: the service's commands.

Imports of the service and of uvicorn happen inside the commands, so that `harvest --help` and
the science commands do not pay for them. Errors follow harvest_cli.errors: what a person can
fix (a bad setting, the database down, the port taken) is a HarvestError, one line and exit 2.
"""

from __future__ import annotations

import argparse
import signal
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from harvest_cli.errors import integer_at_least
from harvest_core.errors import HarvestError


def register(subparsers: Any) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="run the HTTP API and N worker processes",
        description="Run the HTTP API (uvicorn) and supervise N worker processes, restarting any that die. "
        "Settings come from HARVEST_* variables: HARVEST_DATABASE_URL (default sqlite:///./harvest.db), "
        "HARVEST_BLOB_STORE (database, the default, or filesystem: files under HARVEST_DATA_DIR, default "
        "./harvest-data), "
        "HARVEST_LEASE_SECONDS (default 30).",
    )
    serve.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    serve.add_argument(
        "--workers", type=integer_at_least(0), default=2, help="worker processes to run beside the API (default 2)"
    )
    serve.add_argument(
        "--api-workers",
        type=integer_at_least(1),
        default=1,
        metavar="N",
        help="API processes on the one port, to use more cores (uvicorn workers; default 1)",
    )
    serve.set_defaults(func=_guard(cmd_serve))

    worker = subparsers.add_parser(
        "worker",
        help="run one worker against HARVEST_DATABASE_URL",
        description="Run one worker process: it claims evaluation jobs from the database and runs them.",
    )
    worker.set_defaults(func=_guard(cmd_worker))

    apikey = subparsers.add_parser("apikey", help="create, list or revoke API keys")
    keys = apikey.add_subparsers(dest="apikey_command", metavar="ACTION", required=True)
    create = keys.add_parser("create", help="create a key and print its token (alone on one line)")
    create.add_argument("--name", required=True, help="what the key is for")
    create.add_argument(
        "--create-database",
        action="store_true",
        help="create the SQLite database if it does not exist (by default a missing one is an error)",
    )
    create.set_defaults(func=_guard(cmd_apikey_create))
    listing = keys.add_parser("list", help="list keys (never their tokens)")
    listing.set_defaults(func=_guard(cmd_apikey_list))
    revoke = keys.add_parser(
        "revoke", help="revoke a key: its token stops working within HARVEST_AUTH_CACHE_SECONDS (default 2 s)"
    )
    revoke.add_argument("id", help="the key's id, as `harvest apikey list` shows it")
    revoke.set_defaults(func=_guard(cmd_apikey_revoke))

    db = subparsers.add_parser("db", help="database maintenance")
    actions = db.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    up = actions.add_parser("upgrade", help="apply the schema migrations (the API also does on start)")
    up.add_argument("--revision", default="head", help=argparse.SUPPRESS)
    up.set_defaults(func=_guard(cmd_db_upgrade))


def _guard(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Name the service's errors a person can fix (bad URL, database down) as HarvestErrors."""

    def run(args: argparse.Namespace) -> int:
        from pydantic import ValidationError
        from sqlalchemy.exc import SQLAlchemyError

        from harvest_store.db import DatabaseConfigError

        try:
            return command(args)
        except DatabaseConfigError as exc:
            raise HarvestError(str(exc)) from None
        except ValidationError as exc:
            first = exc.errors()[0]
            raise HarvestError(f"invalid setting HARVEST_{str(first['loc'][0]).upper()}: {first['msg']}") from None
        except SQLAlchemyError as exc:
            detail = str(getattr(exc, "orig", None) or exc).strip().splitlines()
            raise HarvestError(f"database error: {detail[0] if detail else type(exc).__name__}") from None

    return run


def _database() -> Any:
    from harvest_store.db import Database
    from service.config import Settings
    from service.migrate import upgrade

    settings = Settings()
    upgrade(settings.database_url)
    return Database(settings.database_url, busy_timeout_s=settings.sqlite_busy_timeout_seconds, pool_size=1)


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from harvest_store.db import Database
    from service.config import Settings
    from service.migrate import current_revision, upgrade

    settings = Settings()
    upgrade(settings.database_url, args.revision)
    db = Database(settings.database_url, pool_size=1)
    try:
        print(f"database at revision {current_revision(db)}")
    finally:
        db.dispose()
    return 0


def _database_named(url: str, create: bool) -> str:
    """The database `url` names, for a person (a SQLite file as its absolute path, a server's
    URL without its password); HarvestError for a SQLite file that does not exist unless
    `create`: a key in a fresh ./harvest.db is a token the server (reading another) rejects."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if not parsed.drivername.startswith("sqlite"):
        return parsed.render_as_string(hide_password=True)
    path = Path(parsed.database or "").resolve()
    if not create and not path.exists():
        raise HarvestError(
            f"no database at {path} (HARVEST_DATABASE_URL {url}, a path relative to this directory): run where "
            "`harvest serve` runs, set HARVEST_DATABASE_URL to the server's database, or pass --create-database"
        )
    return f"SQLite {path}"


def cmd_apikey_create(args: argparse.Namespace) -> int:
    from service.auth import create_key
    from service.config import Settings

    named = _database_named(Settings().database_url, args.create_database)
    db = _database()
    try:
        _, token = create_key(db, args.name)
    except ValueError as exc:
        raise HarvestError(str(exc)) from None
    finally:
        db.dispose()
    print(token)  # alone on its line, so that `TOKEN=$(harvest apikey create --name x)` works
    print(f"harvest: key {args.name!r} written to {named}", file=sys.stderr)
    return 0


def cmd_apikey_list(_args: argparse.Namespace) -> int:
    from datetime import UTC, datetime

    from service.auth import list_keys

    db = _database()
    try:
        keys = list_keys(db)
    finally:
        db.dispose()
    print(f"{'ID':<28} {'PREFIX':<13} {'CREATED (UTC)':<20} {'STATUS':<8} NAME")
    for key in keys:
        created = datetime.fromtimestamp(key.created_at, tz=UTC).strftime("%Y-%m-%d %H:%M:%S")
        status = "revoked" if key.revoked_at is not None else "active"
        print(f"{key.id:<28} {key.prefix + '…':<13} {created:<20} {status:<8} {key.name}")
    return 0


def cmd_apikey_revoke(args: argparse.Namespace) -> int:
    from service.auth import revoke_key

    db = _database()
    try:
        found = revoke_key(db, args.id)
    finally:
        db.dispose()
    if not found:
        raise HarvestError(f"no API key {args.id!r} (see `harvest apikey list`)")
    print(f"revoked {args.id}")
    return 0


def cmd_worker(_args: argparse.Namespace) -> int:
    from service.config import Settings
    from service.migrate import upgrade
    from workers.worker import main as worker_main

    # A worker may be the first process to meet a fresh database; upgrading is idempotent and
    # serialised between processes (see service/migrations/env.py).
    upgrade(Settings().database_url)
    return worker_main([])


def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    from harvest_store.db import redact_url
    from service.config import Settings
    from service.main import create_app
    from service.migrate import upgrade
    from service.server import uvicorn_config
    from workers.config import WorkerSettings
    from workers.supervisor import Supervisor

    settings = Settings()
    upgrade(settings.database_url)  # before the workers start, so they find the tables
    _check_port(args.host, args.port)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # One API process serves this app; several build their own (service.server.api_app).
    app = create_app(settings.model_copy(update={"migrate_on_start": False})) if args.api_workers == 1 else None
    from harvest_store.db import Database
    from workers.store import JobStore

    # Its own small pool: the supervisor gives a dead worker's job back to the queue at once.
    store = JobStore(Database(settings.database_url, busy_timeout_s=settings.sqlite_busy_timeout_seconds, pool_size=1))
    supervisor = Supervisor(args.workers, grace_seconds=WorkerSettings().grace_seconds, store=store)
    host = f"[{args.host}]" if ":" in args.host else args.host
    print(
        f"harvest: API on http://{host}:{args.port} (OpenAPI at /docs, dashboard at /ui), {args.api_workers} "
        f"API process(es), {args.workers} worker(s), "
        f"database {redact_url(settings.database_url)}\n"
        f"harvest: create a token with `harvest apikey create --name NAME`, then send "
        f"`Authorization: Bearer TOKEN`; stop with Ctrl-C",
        flush=True,
    )
    # uvicorn handles SIGINT/SIGTERM itself, then raises the signal again under the handler it
    # found: SIGTERM's default would end this process there, before the workers are stopped.
    previous = {sig: signal.signal(sig, _stop_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    supervisor.start()
    try:
        config = uvicorn_config(app, args.host, args.port, settings, workers=args.api_workers)
        started = run_api(config)
        if not started:
            raise HarvestError(f"the API could not start on {args.host}:{args.port}")
    except _Stopped:
        pass  # the API has shut down on that signal; now the workers
    except SystemExit as exc:  # uvicorn exits when it cannot start (e.g. the port was taken)
        if exc.code not in (0, None):
            raise HarvestError(f"the API could not start on {args.host}:{args.port}") from None
    finally:
        # While the workers stop, another Ctrl-C (KeyboardInterrupt) makes them skip their grace.
        for sig in previous:
            signal.signal(sig, signal.default_int_handler)
        try:
            supervisor.stop()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            store.db.dispose()
    return 0


def run_api(config: Any) -> bool:
    """Serve until stopped; False when the API could not start. Several processes run under
    uvicorn's supervisor (one socket, restarted when they die), which takes SIGINT and SIGTERM
    itself and returns once it has stopped them."""
    import uvicorn

    if config.workers == 1:
        server = uvicorn.Server(config)
        server.run()
        return server.started
    from uvicorn.config import STARTUP_FAILURE
    from uvicorn.supervisors import Multiprocess

    sock = config.bind_socket()
    try:
        processes = Multiprocess(config, sockets=[sock])
        processes.run()
    finally:
        sock.close()
    return not any(p.process.exitcode == STARTUP_FAILURE for p in processes.processes)


class _Stopped(Exception):
    """SIGINT or SIGTERM, raised again by uvicorn once it has shut the API down."""


def _stop_signal(signum: int, _frame: Any) -> None:
    raise _Stopped(signal.Signals(signum).name)


def _check_port(host: str, port: int) -> None:
    """Fail with one clear line before anything starts when the address cannot be bound."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            raise HarvestError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
