"""Issue 12: workers on several machines need nothing but HARVEST_DATABASE_URL.

The API and two worker processes share only a PostgreSQL schema: each has a data directory of
its own (as on separate hosts), and the uploaded policy reaches the workers through the
database (harvest_store.blobs.DatabaseBlobs), where before it had to be on a shared filesystem."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from harvest_store.db import Database
from service.auth import create_key
from service.main import create_app
from tests.service.api_helpers import TestClient, bearer, make_settings, upload
from tests.workers.pg_schema import postgres_schema_url
from workers.store import JobStore

pytestmark = [pytest.mark.postgres, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[2]


def _wait_for(predicate, timeout: float, what: str, logs=lambda: "") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}\n{logs()[-4000:]}")
        time.sleep(0.1)


@pytest.fixture
def pg_url() -> Iterator[str]:
    yield from postgres_schema_url()


def test_two_workers_sharing_only_postgresql_run_uploaded_policies(
    pg_url: str, tmp_path: Path, policy_bytes: bytes
) -> None:
    url = pg_url
    settings = make_settings(tmp_path / "api-host", database_url=url)
    hosts = [tmp_path / f"worker-host-{i}" for i in range(2)]
    procs: list[subprocess.Popen[bytes]] = []
    with TestClient(create_app(settings)) as client:
        key, token = create_key(client.app.state.services.db, "multi")
        policy = upload(client, token, policy_bytes).json()["id"]
        store = JobStore(Database(url))
        try:
            for host in hosts:
                host.mkdir(parents=True)
                env = {
                    **os.environ,
                    "HARVEST_DATABASE_URL": url,
                    "HARVEST_DATA_DIR": str(host / "data"),
                    "HARVEST_POLL_SECONDS": "0.05",
                    "FAKE_JOB_DELAY": "0.05",
                    "PYTHONPATH": str(REPO),
                }
                log = open(host / "worker.log", "wb")  # noqa: SIM115 - lives with the process
                procs.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "workers", "--run-job", "tests.workers.fake_jobs:slow_real"],
                        env=env,
                        cwd=host,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                    )
                )

            def logs() -> str:
                return "".join((h / "worker.log").read_text(errors="replace") for h in hosts)

            _wait_for(lambda: store.registry.live(within_seconds=30) == 2, 120, "two workers", logs)
            request = {
                "scenario": "preset:paper-4-targets",
                "policy": policy,
                "attacks": ["uniform"],
                "epsilons": [0.05],
                "episodes": 2,
            }
            ids = [
                client.post("/v1/evaluations", json=request | {"seed": i}, headers=bearer(token)).json()["id"]
                for i in range(4)
            ]
            _wait_for(
                lambda: all(
                    client.get(f"/v1/evaluations/{i}", headers=bearer(token)).json()["status"] == "succeeded"
                    for i in ids
                ),
                180,
                "four evaluations",
                logs,
            )
            jobs = [client.get(f"/v1/evaluations/{i}", headers=bearer(token)).json() for i in ids]
            workers_used = {store.get(key.id, i).worker_id for i in ids}
        finally:
            for proc in procs:
                proc.terminate()
            for proc in procs:
                proc.wait(timeout=60)
            store.db.dispose()
    assert all(j["result"]["policy_sha256"] == j["policy_sha256"] for j in jobs)
    # Every evaluation was run by a worker of one of the hosts; which host took which is the
    # queue's business (a busy machine may let one host take all four), not asserted here.
    assert None not in workers_used and 1 <= len(workers_used) <= 2, workers_used
    # Nothing was written to any machine's disk: the file lives in the database.
    assert not any((h / "data").exists() for h in hosts) and not (settings.data_dir / "policies").exists()
