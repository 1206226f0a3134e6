"""Dashboard sessions: sign in once with an API key, then an HttpOnly, SameSite=Strict cookie.

A session is a row of `ui_sessions` (service.tables), made at sign-in and deleted at sign-out:
- the cookie holds a random token (32 bytes from `secrets`), fresh at every sign-in, and the
  row holds only its sha256, so neither the API key nor a usable session is ever stored;
- every API process can check any cookie (the database is the one place sessions live);
- signing out ends that session for every copy of its cookie; revoking the key ends all of
  the key's sessions (the lookup checks revoked_at); a session ends after SESSION_SECONDS.
The cookie is read strictly (exactly TOKEN_CHARS characters of the URL-safe alphabet) before
anything else happens: any other value is no session.
CSRF: every POST carries a token derived from the session's own secret (a hidden form field),
and the cookie is SameSite=Strict, so another site can neither read nor ride it.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

from fastapi import Request, Response
from sqlalchemy import delete, insert, select

from harvest_store.db import Database
from service.tables import api_keys, ui_sessions

COOKIE = "harvest_session"
SESSION_SECONDS = 8 * 3600  # a working day; then sign in again
TOKEN_BYTES = 32
TOKEN_CHARS = 43  # secrets.token_urlsafe(32): base64url without padding
_TOKEN = re.compile(rf"[A-Za-z0-9_-]{{{TOKEN_CHARS}}}", re.ASCII)


@dataclass(frozen=True)
class UiSession:
    owner: str
    key_name: str
    cookie: str
    csrf: str


def _session_id(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _csrf(token: str) -> str:
    return hmac.new(token.encode(), b"harvest.csrf", hashlib.sha256).hexdigest()


def new_session(db: Database, owner: str) -> str:
    """Start a session for the key `owner` and return its cookie value (a fresh random token).
    Sessions that have ended by time are deleted on the way."""
    token = secrets.token_urlsafe(TOKEN_BYTES)
    now = time.time()
    with db.write() as conn:
        conn.execute(delete(ui_sessions).where(ui_sessions.c.expires_at < now))
        conn.execute(
            insert(ui_sessions).values(
                id=_session_id(token), owner=owner, created_at=now, expires_at=now + SESSION_SECONDS
            )
        )
    return token


def end_session(db: Database, cookie: str) -> None:
    """Sign-out: the session of this cookie ends for every copy of it."""
    if _TOKEN.fullmatch(cookie):
        with db.write() as conn:
            conn.execute(delete(ui_sessions).where(ui_sessions.c.id == _session_id(cookie)))


def read_session(db: Database, request: Request) -> UiSession | None:
    """The signed-in owner of this request, or None (no, malformed, expired, ended or revoked
    session)."""
    cookie = request.cookies.get(COOKIE, "")
    if not _TOKEN.fullmatch(cookie):
        return None
    query = (
        select(api_keys.c.id, api_keys.c.name)
        .select_from(ui_sessions.join(api_keys, ui_sessions.c.owner == api_keys.c.id))
        .where(
            ui_sessions.c.id == _session_id(cookie),
            ui_sessions.c.expires_at > time.time(),
            api_keys.c.revoked_at.is_(None),
        )
    )
    with db.read() as conn:
        row = conn.execute(query).first()
    if row is None:
        return None
    return UiSession(owner=row.id, key_name=row.name, cookie=cookie, csrf=_csrf(cookie))


def csrf_ok(ui: UiSession, token: str | None, request: Request) -> bool:
    """A POST is the dashboard's own: its form's CSRF token matches, and a browser that says
    where the request comes from (Origin) says this server."""
    return same_origin(request) and token is not None and hmac.compare_digest(token.encode(), ui.csrf.encode())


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
