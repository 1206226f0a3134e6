"""Dashboard sessions: sign in once with an API key, then an HttpOnly, SameSite=Strict cookie.

The cookie is `key_id.expiry.mac`, where mac = HMAC-SHA256 keyed with the key's stored
token_sha256 (a secret the server holds and the browser never sees). So:
- the token itself is never stored in the browser, and a cookie cannot be forged without the
  database;
- every API process can check any cookie (no per-process secret to share);
- revoking the key ends its sessions at once (the lookup checks revoked_at).
CSRF: every POST carries a token derived from the same secret and the session (a hidden form
field), and the cookie is SameSite=Strict, so another site can neither read nor ride it.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from fastapi import Request, Response
from sqlalchemy import Row, select

from harvest_store.db import Database
from service.tables import api_keys

COOKIE = "harvest_session"
SESSION_SECONDS = 8 * 3600  # a working day; then sign in again


@dataclass(frozen=True)
class UiSession:
    owner: str
    key_name: str
    cookie: str
    csrf: str


def _mac(secret: str, message: str) -> str:
    return hmac.new(secret.encode(), message.encode(), hashlib.sha256).hexdigest()


def _key(db: Database, key_id: str) -> Row[Any] | None:
    with db.read() as conn:
        return conn.execute(select(api_keys).where(api_keys.c.id == key_id, api_keys.c.revoked_at.is_(None))).first()


def new_cookie(db: Database, owner: str, now: float | None = None) -> str:
    key = _key(db, owner)
    if key is None:
        raise LookupError(owner)
    expiry = int((now or time.time()) + SESSION_SECONDS)
    return f"{owner}.{expiry}.{_mac(key.token_sha256, f'session.{owner}.{expiry}')}"


def read_session(db: Database, request: Request) -> UiSession | None:
    """The signed-in owner of this request, or None (no, expired, forged or revoked cookie)."""
    cookie = request.cookies.get(COOKIE, "")
    parts = cookie.split(".")
    if len(parts) != 3 or len(cookie) > 200 or not parts[1].isdigit() or int(parts[1]) < time.time():
        return None
    owner, expiry, mac = parts
    key = _key(db, owner)
    if key is None or not hmac.compare_digest(mac, _mac(key.token_sha256, f"session.{owner}.{expiry}")):
        return None
    return UiSession(owner=owner, key_name=key.name, cookie=cookie, csrf=_mac(key.token_sha256, f"csrf.{cookie}"))


def csrf_ok(ui: UiSession, token: str | None, request: Request) -> bool:
    """A POST is the dashboard's own: its form's CSRF token matches, and a browser that says
    where the request comes from (Origin) says this server."""
    return same_origin(request) and token is not None and hmac.compare_digest(token, ui.csrf)


def same_origin(request: Request) -> bool:
    """No Origin header (an old browser, a script), or one naming the host this request was
    sent to. The host, not the scheme: behind a TLS-terminating proxy the app sees http while
    the browser says https."""
    origin = request.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc.lower() == request.headers.get("host", request.url.netloc).lower()


def set_cookie(response: Response, request: Request, value: str) -> None:
    response.set_cookie(
        COOKIE,
        value,
        max_age=SESSION_SECONDS,
        path="/ui",
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",  # http on loopback must still work for `make run`
    )


def clear_cookie(response: Response) -> None:
    response.delete_cookie(COOKIE, path="/ui", httponly=True, samesite="strict")
