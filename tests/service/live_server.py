"""A real HTTP server in this process: the app under uvicorn on a free loopback port and one
worker, each in a thread. For tests that need a URL (harvest remote, a browser), without the
seconds `harvest serve` spends starting processes that import torch."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import httpx
import uvicorn

from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker


@dataclass
class Live:
    url: str
    db: Database

    def token(self, name: str = "live") -> str:
        return create_key(self.db, name)[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextmanager
def live_server(settings: Settings, *, workers: int = 1) -> Iterator[Live]:
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    )
    api = threading.Thread(target=server.run, daemon=True)
    api.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:  # the lifespan migrates the database before the first answer
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200 and server.started:
                break
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)
    db = Database(settings.database_url)
    ws = WorkerSettings(
        database_url=settings.database_url,
        data_dir=settings.data_dir,
        lease_seconds=5,
        poll_seconds=0.05,
        grace_seconds=0.0,
    )
    running = [Worker(JobStore(db), ws) for _ in range(workers)]
    threads = [threading.Thread(target=w.run, kwargs={"install_signals": False}, daemon=True) for w in running]
    for t in threads:
        t.start()
    try:
        yield Live(url, db)
    finally:
        for w in running:
            w.request_stop()
            w.request_stop()  # a second call: the job in hand stops now
        for t in threads:
            t.join(timeout=30)
        server.should_exit = True
        api.join(timeout=30)
        db.dispose()
