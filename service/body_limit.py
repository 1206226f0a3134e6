"""How a request body may arrive: its framing, its size and how long it may take, enforced
while it streams in.

- Size: a client cannot make the server buffer (or spool to disk) more than the cap, whatever
  Content-Length it claims or omits (413).
- Framing: both Content-Length and Transfer-Encoding, or Content-Length twice, is a request
  two parsers may split differently (request smuggling, RFC 9112 §6.3): refused (400).
- Time: the whole body must arrive within `body_timeout` seconds of its headers, so a client
  that declares more than it sends cannot hold a connection (and a task) for ever (408).
- A response sent before the body was read to its end (an early 401, 413, 415...) closes the
  connection: otherwise the server keeps reading whatever the client goes on sending, and a
  client trickling bytes keeps the connection open indefinitely.
"""

from __future__ import annotations

import anyio
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import problem_response

# Multipart framing around the file itself (boundaries, part headers, a filename).
MULTIPART_SLACK = 64 * 1024


class BodyLimitMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        *,
        json_limit: int,
        upload_limit: int,
        upload_paths: tuple[str, ...],
        body_timeout: float = 60.0,
    ) -> None:
        self.app = app
        self.json_limit = json_limit
        self.upload_limit = upload_limit + MULTIPART_SLACK
        self.upload_paths = upload_paths
        self.body_timeout = body_timeout

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        # A request that declares no body (a GET, the most polled) has nothing to limit: passed
        # through without the wrappers below, which would change nothing for it.
        if not any(name in _FRAMING for name, _ in scope["headers"]):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        body_done = False

        async def closing_send(message: Message) -> None:
            if message["type"] == "http.response.start" and not body_done:
                message = {**message, "headers": [*message.get("headers", []), (b"connection", b"close")]}
            await send(message)

        lengths = headers.getlist("content-length")
        if len(lengths) > 1 or (lengths and "transfer-encoding" in headers):
            await problem_response(
                Request(scope), 400, "ambiguous framing: send Content-Length once, or Transfer-Encoding, not both"
            )(scope, receive, closing_send)
            return
        limit = self.upload_limit if scope["path"] in self.upload_paths else self.json_limit
        declared = lengths[0] if lengths else ""
        if declared.isdigit() and int(declared) > limit:
            await problem_response(Request(scope), 413, _detail(limit))(scope, receive, closing_send)
            return
        body_done = not declared.isdigit() and "transfer-encoding" not in headers or declared == "0"
        deadline = anyio.current_time() + self.body_timeout
        received = 0

        async def limited_receive() -> Message:
            nonlocal received, body_done
            if body_done:
                return await receive()  # only http.disconnect is left to come
            with anyio.move_on_after(deadline - anyio.current_time()) as scope_:
                message = await receive()
            if scope_.cancelled_caught:
                # Raised inside the route's body parsing; the problem+json handler answers.
                raise HTTPException(408, detail=f"the request body did not arrive within {self.body_timeout:g} s")
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                body_done = not message.get("more_body", False)
                if received > limit:
                    raise HTTPException(413, detail=_detail(limit))
            return message

        await self.app(scope, limited_receive, closing_send)


_FRAMING = (b"content-length", b"transfer-encoding")  # ASGI header names are lower-case


def _detail(limit: int) -> str:
    return f"request body over the limit of {limit} bytes"
