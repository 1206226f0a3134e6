"""What routes depend on: the app's services (built once in the lifespan) and the caller."""

from __future__ import annotations

import functools
import hmac
import logging
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.models import HTTPBearer as HTTPBearerModel
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.base import SecurityBase
from fastapi.security.utils import get_authorization_scheme_param

from harvest_core.policies.bundle import PolicyBundle
from harvest_store.blobs import BlobMissing, BlobStore, open_blobs
from harvest_store.db import Database
from service.auth import TokenCache, authenticate, hash_token
from service.config import Settings
from service.errors import Problem
from service.metrics import RequestMetrics
from workers.runner import StoredPolicyUnreadable, read_stored_bundle
from workers.store import JobStore

log = logging.getLogger("harvest.service")


@dataclass
class Services:
    settings: Settings
    db: Database
    store: JobStore
    metrics: RequestMetrics = field(default_factory=RequestMetrics)

    def __post_init__(self) -> None:
        self.blobs: BlobStore = open_blobs(self.settings, self.db)
        self.tokens = TokenCache(self.settings.auth_cache_seconds)
        # Bundles are content-addressed, hence immutable: a parsed one can be reused by every
        # submission that names it. A handful, because a bundle may be 16 MiB.
        self.bundle = functools.lru_cache(maxsize=4)(self._load_bundle)

    def _load_bundle(self, sha256: str) -> PolicyBundle:
        """The stored bundle of an accepted policy; a 503 when this process cannot find its
        file, a 500 when the file is damaged: both logged, both the server's fault."""
        try:
            return read_stored_bundle(self.blobs, sha256)
        except StoredPolicyUnreadable as exc:
            log.error("policy blob %s unreadable: %s", sha256, exc)
            raise Problem(
                500,
                f"the stored file of this policy (sha256 {sha256}) is damaged on this server; nothing is wrong with "
                "the request: tell the server's operator",
            ) from None
        except BlobMissing as exc:
            # The row exists, so the upload was stored, but not where this process looks: a
            # deployment problem (a filesystem store not shared by every API process, or a
            # data dir lost or remounted), not the client's.
            log.error("policy blob %s missing: %s", sha256, exc)
            raise Problem(
                503,
                f"the stored file of this policy (sha256 {sha256}) is missing from this server's blob store; "
                "the server is misconfigured (with HARVEST_BLOB_STORE=filesystem every API process and worker must "
                "share one HARVEST_DATA_DIR, and it must persist): retry later, or tell its operator",
                headers={"Retry-After": "60"},
            ) from None

    @classmethod
    def open(cls, settings: Settings, metrics: RequestMetrics) -> Services:
        db = Database(settings.database_url, busy_timeout_s=settings.sqlite_busy_timeout_seconds)
        store = JobStore(db)
        metrics.watch_jobs(store, settings.lease_seconds)
        return cls(settings=settings, db=db, store=store, metrics=metrics)


async def get_services(request: Request) -> Services:  # async: no threadpool hop for a lookup
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]

_BEARER_DESCRIPTION = "a token from `harvest apikey create --name NAME`"
_bearer = HTTPBearer(auto_error=False, description=_BEARER_DESCRIPTION)
_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="harvest"'}
_INVALID = {"WWW-Authenticate": 'Bearer realm="harvest", error="invalid_token"'}


@dataclass(frozen=True, slots=True)
class Caller:
    """Who presents the request (the id of its API key), and the app's services."""

    owner: str
    services: Services


class BearerCaller(SecurityBase):
    """`Authorization: Bearer TOKEN` resolved to its caller in one dependency that reads only the
    request: FastAPI solves each dependency of a request anew (its cache key, its parameters),
    and on the most polled route three of them (services, bearer, owner) cost more than the
    route's own work (docs/benchmarks.md, API). A SecurityBase with HTTPBearer's model and name,
    so the OpenAPI document describes the same scheme as `_bearer` does."""

    def __init__(self) -> None:
        self.model = HTTPBearerModel(description=_BEARER_DESCRIPTION)
        self.scheme_name = "HTTPBearer"

    async def __call__(self, request: Request) -> Caller:
        """The caller; 401 (with a Bearer challenge) without a valid, unrevoked token."""
        services: Services = request.app.state.services
        scheme, token = get_authorization_scheme_param(request.headers.get("authorization"))
        if not token or scheme.lower() != "bearer":
            raise Problem(401, "missing bearer token: send Authorization: Bearer TOKEN", headers=_CHALLENGE)
        owner = services.tokens.get(hash_token(token))  # in memory: no thread hop, no query
        if owner is None:
            owner = await run_in_threadpool(authenticate, services.db, token, services.tokens)
        if owner is None:
            raise Problem(401, "invalid or revoked API key", headers=_INVALID)
        return Caller(owner, services)


AuthenticatedCaller = Annotated[Caller, Depends(BearerCaller())]


async def current_owner(caller: AuthenticatedCaller) -> str:
    """The id of the API key presenting the request (AuthenticatedCaller)."""
    return caller.owner


CurrentOwner = Annotated[str, Depends(current_owner)]


async def metrics_access(
    services: ServicesDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """/metrics shows every owner's job counts: only for HARVEST_METRICS_TOKEN, and off (404)
    while none is configured."""
    expected = services.settings.metrics_token
    if expected is None:
        raise Problem(404, "metrics are off on this server: its operator sets HARVEST_METRICS_TOKEN to turn them on")
    if credentials is None:
        raise Problem(401, "missing bearer token: send Authorization: Bearer METRICS_TOKEN", headers=_CHALLENGE)
    if not hmac.compare_digest(credentials.credentials.encode(), expected.get_secret_value().encode()):
        raise Problem(401, "invalid metrics token", headers=_INVALID)


MetricsAccess = Depends(metrics_access)
