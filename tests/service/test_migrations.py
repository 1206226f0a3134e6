"""The migrations create exactly the tables' schema (harvest_store.tables and service.tables), on SQLite
and PostgreSQL, also when several processes start at once."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from harvest_store.db import Database
from service.migrate import alembic_config, current_revision, head_revision, upgrade
from service.tables import metadata

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'state' / 'm.db'}"  # a folder that does not exist yet
    else:
        from tests.workers.pg_schema import postgres_schema_url

        yield from postgres_schema_url()


def test_migrations_match_the_tables(empty_url: str) -> None:
    upgrade(empty_url)
    db = Database(empty_url)
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), metadata)
    assert diff == []
    assert current_revision(db) == head_revision()
    command.downgrade(alembic_config(empty_url), "base")
    assert current_revision(db) is None
    db.dispose()


def test_concurrent_upgrades(empty_url: str) -> None:
    code = f"from service.migrate import upgrade; upgrade({empty_url!r})"
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stderr=subprocess.PIPE) for _ in range(4)]
    errors = [p.communicate(timeout=120)[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, errors
    db = Database(empty_url)
    assert current_revision(db) == head_revision()
    db.dispose()


def test_reports_from_before_spec_v2_are_marked_arrival_and_their_verdict_copied(empty_url: str) -> None:
    import sqlalchemy as sa

    command.upgrade(alembic_config(empty_url), "0002")
    db = Database(empty_url)
    jobs = sa.table(
        "jobs",
        *(
            sa.column(c)
            for c in (
                "id",
                "owner",
                "status",
                "policy_id",
                "progress",
                "attempts",
                "max_attempts",
                "cancel_requested",
                "created_at",
            )
        ),
        sa.column("payload", sa.JSON),
        sa.column("result", sa.JSON),
        sa.column("gate_passed", sa.Boolean),
    )
    common = {
        "owner": "o",
        "status": "succeeded",
        "payload": {},
        "policy_id": "p",
        "progress": 1.0,
        "attempts": 1,
        "max_attempts": 3,
        "cancel_requested": False,
        "created_at": 0.0,
    }
    old = {"conditions": [], "gate": {"passed": False, "checks": []}}
    new = {"conditions": [], "gate": None, "termination": "data"}
    with db.engine.begin() as conn:
        conn.execute(
            sa.insert(jobs),
            [
                {**common, "id": "j1", "result": old},
                {**common, "id": "j2", "result": new},
                {**common, "id": "j3", "status": "queued", "result": None},
            ],
        )
    upgrade(empty_url)
    with db.engine.connect() as conn:
        rows = {r.id: r for r in conn.execute(sa.select(jobs.c.id, jobs.c.result, jobs.c.gate_passed))}
    assert rows["j1"].result == {**old, "termination": "arrival"} and rows["j1"].gate_passed is False
    assert rows["j2"].result == new and rows["j2"].gate_passed is None
    assert rows["j3"].result is None
    db.dispose()


def test_jobs_from_before_the_cost_model_keep_no_estimate(empty_url: str) -> None:
    import sqlalchemy as sa

    command.upgrade(alembic_config(empty_url), "0003")
    db = Database(empty_url)
    jobs = sa.table(
        "jobs",
        *(
            sa.column(c)
            for c in (
                "id",
                "owner",
                "status",
                "policy_id",
                "progress",
                "attempts",
                "max_attempts",
                "cancel_requested",
                "created_at",
            )
        ),
        sa.column("payload", sa.JSON),
    )
    with db.engine.begin() as conn:
        conn.execute(
            sa.insert(jobs),
            [
                {
                    "id": "j1",
                    "owner": "o",
                    "status": "queued",
                    "payload": {},
                    "policy_id": "p",
                    "progress": 0.0,
                    "attempts": 0,
                    "max_attempts": 3,
                    "cancel_requested": False,
                    "created_at": 0.0,
                }
            ],
        )
    upgrade(empty_url)
    with db.engine.connect() as conn:
        assert conn.execute(sa.text("SELECT estimated_seconds FROM jobs WHERE id = 'j1'")).scalar_one() is None
    command.downgrade(alembic_config(empty_url), "0003")
    with db.engine.connect() as conn:
        assert "estimated_seconds" not in {c["name"] for c in sa.inspect(conn).get_columns("jobs")}
    db.dispose()
