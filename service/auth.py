"""API keys: created and revoked from the command line, checked on every /v1 request.

A token is 32 random bytes (urlsafe base64) behind a fixed prefix. Only its sha256 is stored:
the token has far more entropy than a password, so a fast unsalted hash cannot be brute-forced,
and a database dump reveals no usable token. The lookup is by hash; the final comparison is
constant-time all the same, so that nothing about a stored hash leaks through timing.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Row, func, select, update

from harvest_store.db import Database
from harvest_store.ids import sortable_id
from service.tables import api_keys, insert_row

TOKEN_PREFIX = "hvst_"


@dataclass(frozen=True)
class KeyInfo:
    id: str
    name: str
    prefix: str
    created_at: float
    revoked_at: float | None


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def create_key(db: Database, name: str) -> tuple[KeyInfo, str]:
    """A new key; the token is returned once and never stored."""
    name = name.strip()
    if not name or len(name) > 200 or "\x00" in name:
        raise ValueError("a key name must be 1 to 200 characters")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    values = {
        "id": sortable_id("key_"),
        "name": name,
        "token_sha256": hash_token(token),
        "prefix": token[: len(TOKEN_PREFIX) + 6],
        "created_at": time.time(),
    }
    row = insert_row(db, api_keys, values)
    return _info(row), token


def list_keys(db: Database) -> list[KeyInfo]:
    with db.read() as conn:
        return [_info(k) for k in conn.execute(select(api_keys).order_by(api_keys.c.id))]


def revoke_key(db: Database, key_id: str) -> bool:
    """False when there is no such key (revoking twice is fine: the first time counts)."""
    first_time = func.coalesce(api_keys.c.revoked_at, time.time())  # a revoked key keeps its time
    with db.write() as conn:
        matched = conn.execute(update(api_keys).where(api_keys.c.id == key_id).values(revoked_at=first_time)).rowcount
    return matched == 1


class TokenCache:
    """Tokens verified in the last `ttl` seconds, by their sha256: a client polling a job then
    costs one query, not two. Only successes are kept, so a new key works at once; a revoked
    one stops working within `ttl` (0 turns the cache off)."""

    def __init__(self, ttl: float, maxsize: int = 4096, clock: Callable[[], float] = time.monotonic) -> None:
        """`clock`: seconds on a clock that never steps back (tests pass one they move)."""
        self.ttl = ttl
        self.maxsize = maxsize
        self.clock = clock
        self._owners: dict[str, tuple[str, float]] = {}

    def get(self, digest: str) -> str | None:
        hit = self._owners.get(digest)
        if hit is None or self.clock() - hit[1] > self.ttl:
            return None
        return hit[0]

    def put(self, digest: str, owner: str) -> None:
        if self.ttl <= 0:
            return
        if len(self._owners) >= self.maxsize:
            self._owners.clear()  # crude, but bounded; a refill is one query per key
        self._owners[digest] = (owner, self.clock())


def authenticate(db: Database, token: str, cache: TokenCache | None = None) -> str | None:
    """The owner id for a valid, unrevoked token, else None."""
    if not token.startswith(TOKEN_PREFIX) or len(token) > 200:
        return None
    digest = hash_token(token)
    if cache is not None and (owner := cache.get(digest)) is not None:
        return owner
    with db.read() as conn:
        row = conn.execute(
            select(api_keys.c.id, api_keys.c.token_sha256, api_keys.c.revoked_at).where(
                api_keys.c.token_sha256 == digest
            )
        ).first()
    if row is None or row.revoked_at is not None or not hmac.compare_digest(row.token_sha256, digest):
        return None
    if cache is not None:
        cache.put(digest, row.id)
    return row.id


def _info(row: Row[Any]) -> KeyInfo:
    return KeyInfo(row.id, row.name, row.prefix, row.created_at, row.revoked_at)
