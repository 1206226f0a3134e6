"""uvicorn as `harvest serve` runs it: h11 with two changes at the protocol layer, below the
app, a bound on open connections, and optionally several API processes (`--api-workers`).

- Errors the HTTP parser finds before there is a request (a bad or conflicting Content-Length,
  a malformed request line) are answered as application/problem+json like every other error,
  not uvicorn's text/plain.
- A connection's first request must be complete in its headers within `header_timeout`
  seconds of the connection's accept, and each later one within `header_timeout` of its first
  byte (uvicorn has no such timeout: a socket that never sends a byte, or sends headers a byte
  at a time, held its connection for ever). The body's own deadline is the app's
  (service.body_limit); an idle keep-alive connection is uvicorn's timeout_keep_alive.
- At most `max_connections` open connections: one more makes room by closing the connection
  that has waited longest without a request in progress (silent, trickling headers, or idle
  between requests), so that sockets which send nothing cannot shut real clients out. Only
  when every connection is busy with a request is the newcomer answered 503.
"""

from __future__ import annotations

import asyncio
import functools
import json
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from harvest_wire.problems import PROBLEM_JSON, ProblemDetail
from service.config import Settings


def _problem_bytes(status: int, title: str, detail: str) -> bytes:
    return json.dumps(ProblemDetail(title=title, status=status, detail=detail).model_dump(exclude_none=True)).encode()


class HarvestH11Protocol(H11Protocol):
    def __init__(
        self, *args: Any, header_timeout: float = 10.0, max_connections: int | None = None, **kwargs: Any
    ) -> None:
        self.header_timeout = header_timeout
        self.max_connections = max_connections
        super().__init__(*args, **kwargs)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._idle_since = self.loop.time()
        # The clock of the first request starts at the accept: a socket that never sends a byte
        # is closed like one that sends too slowly.
        self._header_timer: asyncio.TimerHandle | None = self.loop.call_later(
            self.header_timeout, self._headers_too_slow
        )
        if self.max_connections is not None and len(self.connections) > self.max_connections:
            self._make_room()

    def _waiting(self) -> bool:
        """No request in progress: waiting for one's headers, or idle between requests."""
        return (
            self.conn.their_state is h11.IDLE
            and (self.cycle is None or self.cycle.response_complete)
            and not self.transport.is_closing()
        )

    def _make_room(self) -> None:
        waiting = [c for c in self.connections if c is not self and isinstance(c, HarvestH11Protocol) and c._waiting()]
        if waiting:
            min(waiting, key=lambda c: c._idle_since)._close_idle()
            return
        body = _problem_bytes(503, "Service Unavailable", "every connection is busy with a request; retry shortly")
        self._write_raw_and_close(503, "Service Unavailable", body, retry_after=1)

    def _close_idle(self) -> None:
        # Nothing is written: the client sent no request (or has had its answers), and a
        # socket that may never read must not keep this one open either. Out of the count now,
        # not when the loop reports the close.
        self.connections.discard(self)
        self.transport.close()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        # Between requests h11 waits in IDLE; the clock of a later request starts with its
        # first byte (until then the connection is uvicorn's idle keep-alive) and is not reset.
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(self.header_timeout, self._headers_too_slow)
        elif self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def on_response_complete(self) -> None:
        self._idle_since = self.loop.time()
        super().on_response_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        super().connection_lost(exc)

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self.conn.their_state is not h11.IDLE or self.transport.is_closing():
            return
        body = _problem_bytes(
            408, "Request Timeout", f"the request headers did not arrive within {self.header_timeout:g} s"
        )
        self._write_raw_and_close(408, "Request Timeout", body)

    def _write_raw_and_close(self, status: int, reason: str, body: bytes, retry_after: int | None = None) -> None:
        # Written raw: h11 sends no response before it has a request.
        extra = "" if retry_after is None else f"retry-after: {retry_after}\r\n"
        head = (
            f"HTTP/1.1 {status} {reason}\r\ncontent-type: {PROBLEM_JSON}\r\n"
            f"content-length: {len(body)}\r\n{extra}connection: close\r\n\r\n"
        )
        self.transport.write(head.encode() + body)
        self.transport.close()

    def send_400_response(self, msg: str) -> None:
        body = _problem_bytes(
            400, "Bad Request", f"malformed HTTP request (for example a bad or conflicting Content-Length): {msg}"
        )
        headers = [
            (b"content-type", PROBLEM_JSON.encode()),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ]
        for event in (
            h11.Response(status_code=400, headers=headers, reason=b"Bad Request"),
            h11.Data(data=body),
            h11.EndOfMessage(),
        ):
            self.transport.write(self.conn.send(event))
        self.transport.close()


APP_FACTORY = "service.server:api_app"


def api_app() -> Any:
    """The app of one of several API processes: uvicorn imports it by name in each process it
    spawns, where Settings come from the same HARVEST_* environment. `harvest serve` has
    migrated the database before it starts them."""
    from service.main import create_app

    return create_app(Settings().model_copy(update={"migrate_on_start": False}))


def uvicorn_config(
    app: Any, host: str, port: int, settings: Settings, *, workers: int = 1, loop: str = "auto", http: str = "harvest"
) -> uvicorn.Config:
    """`app` serves in this process when workers is 1; with more, uvicorn spawns that many
    processes on one socket, each building its own app (APP_FACTORY), since an app object
    cannot be sent to another process. http "harvest" is HarvestH11Protocol; "h11" and
    "httptools" are uvicorn's own, for the benchmark's comparison (benchmarks/api_throughput.py)."""
    # A partial of a module-level class, not a subclass made here: spawned processes unpickle it.
    protocol: Any = (
        functools.partial(
            HarvestH11Protocol,
            header_timeout=settings.header_timeout_seconds,
            max_connections=settings.max_connections,
        )
        if http == "harvest"
        else http
    )
    # HarvestH11Protocol keeps the connections within max_connections by closing idle ones;
    # uvicorn's own limit (503 for every request once reached) then bounds requests in flight.
    limit = settings.max_connections + 1 if http == "harvest" else settings.max_connections
    return uvicorn.Config(
        app if workers == 1 else APP_FACTORY,
        factory=workers > 1,
        workers=workers,
        host=host,
        port=port,
        http=protocol,
        loop=loop,
        log_level="info",
        timeout_graceful_shutdown=10,
        timeout_keep_alive=5,
        limit_concurrency=limit,
    )
