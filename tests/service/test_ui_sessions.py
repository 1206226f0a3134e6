"""Dashboard sessions: a malformed cookie is no session (never a 500), every sign-in gets its own
random session, and signing out ends it on the server for every copy of the cookie."""

from __future__ import annotations

import re
from typing import Any

import anyio
import httpx
import pytest

from harvest_store.db import Database
from service.auth import create_key
from service.ui.session import COOKIE
from tests.service.api_helpers import TestClient


def _sign_in(client: TestClient, token: str) -> str:
    response = client.post("/ui/signin", data={"api_key": token}, follow_redirects=False)
    assert response.status_code == 303, response.text
    return response.cookies[COOKIE]


def _csrf(client: TestClient) -> str:
    return re.search(r'name="csrf" value="([^"]+)"', client.get("/ui/new").text).group(1)  # type: ignore[union-attr]


async def _raw_requests(app: Any, cookie_header: bytes) -> list[httpx.Response]:
    # httpx's ASGI transport passes header bytes as they are (TestClient re-encodes them as
    # UTF-8): a server decodes them as latin-1, so b"\xb2" arrives as "\u00b2".
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as raw:
        return [
            await raw.request(method, path, headers={"Cookie": cookie_header})
            for method, path in (
                ("GET", "/ui/evaluations"),
                ("GET", "/ui/new"),
                ("POST", "/ui/evaluations"),
                ("POST", "/ui/signout"),
            )
        ]


@pytest.mark.parametrize(
    "cookie",
    [b"a.\xb2.b", b"a.\xb9\xb3.b", b"x" * 42 + b"\xb2", b"\xb2" * 43, b"a" * 500, b"..", b"", b"po_x.99999999999.m"],
)
def test_a_malformed_cookie_is_no_session(client: TestClient, db: Database, cookie: bytes) -> None:
    """Issue 28, D1: a superscript digit passed str.isdigit() and then failed int(): a 500."""
    create_key(db, "alice")
    for response in anyio.run(_raw_requests, client.app, COOKIE.encode() + b"=" + cookie):
        assert response.status_code == 303, (response.request.url, response.text)
        assert response.headers["location"].startswith("/ui/signin")


def test_each_sign_in_is_its_own_session_and_sign_out_ends_it(client: TestClient, db: Database) -> None:
    token = create_key(db, "alice")[1]
    first, second = _sign_in(client, token), _sign_in(client, token)
    assert first != second  # the same key, the same second: two sessions
    client.cookies.set(COOKIE, first, path="/ui")
    csrf_first = _csrf(client)
    client.cookies.set(COOKIE, second, path="/ui")
    assert _csrf(client) != csrf_first
    # A copy of the first cookie, kept by someone else, ends with its sign-out...
    client.cookies.set(COOKIE, first, path="/ui")
    assert client.post("/ui/signout", data={"csrf": csrf_first}, follow_redirects=False).status_code == 303
    client.cookies.set(COOKIE, first, path="/ui")
    assert client.get("/ui/evaluations", follow_redirects=False).status_code == 303
    # ... and the second session goes on.
    client.cookies.set(COOKIE, second, path="/ui")
    assert client.get("/ui/evaluations", follow_redirects=False).status_code == 200
