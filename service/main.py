"""`create_app(settings)`: the harvest API. Building the app touches nothing; the database is
opened (and migrated) when the app starts, so `create_app().openapi()` works anywhere."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.routing import APIRoute

from harvest_store.db import redact_url
from service import errors
from service.api_docs import install as install_api_docs
from service.body_limit import BodyLimitMiddleware
from service.config import Settings
from service.deps import Services
from service.direct_routes import include_directly
from service.metrics import MetricsMiddleware, RequestMetrics
from service.migrate import upgrade
from service.openapi_limits import state_limits
from service.openapi_rules import state_rules
from service.routes import episodes, evaluations, health, junit, policies, presets, scenarios
from service.security_headers import SecurityHeadersMiddleware
from service.ui.routes import error_page
from service.ui.routes import install as install_dashboard

API_VERSION = "1.0.0"  # of the HTTP interface; fixed here so the exported document is stable

log = logging.getLogger("harvest.service")

DESCRIPTION = """Robustness evaluation of multi-agent data-harvesting policies (SPEC §9).

Every `/v1` call needs `Authorization: Bearer TOKEN` (from `harvest apikey create --name NAME`);
a token sees only what was created with it. Errors are `application/problem+json` (RFC 9457)."""


DOCUMENT_ORDER = (health, presets, scenarios, policies, evaluations, junit, episodes)


def _operation_id(route: APIRoute) -> str:
    # Stable, readable operationIds (create_evaluation, ...) instead of path-derived ones.
    return route.name


def _disk_full(request: Request) -> bool:
    services = getattr(request.app.state, "services", None)  # None before the lifespan ran
    return services is not None and health.storage_short_of_space(services) is not None


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    request_metrics = RequestMetrics(API_VERSION)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.migrate_on_start:
            await run_in_threadpool(upgrade, settings.database_url)
        services = Services.open(settings, request_metrics)
        app.state.services = services
        log.info("harvest API ready (database %s)", redact_url(services.db.url))
        try:
            yield
        finally:
            services.db.dispose()

    app = FastAPI(
        title="harvest",
        version=API_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
        docs_url=None,  # service.api_docs serves both pages from installed files, not a CDN
        redoc_url=None,
    )
    errors.install(
        app,
        pages=("/ui", error_page),  # the dashboard's errors are its pages
        disk_full=_disk_full,
    )
    generate_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate_openapi()  # caches in app.openapi_schema
            errors.add_problem_schemas(schema)
            state_limits(schema)
            state_rules(schema)
            # The document lists the resources in the order a reader meets them, not the
            # order of matching below.
            order = [route.path for module in DOCUMENT_ORDER for route in module.router.routes]
            schema["paths"] = {path: schema["paths"][path] for path in sorted(schema["paths"], key=order.index)}
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    # Routes are tried in order, and FastAPI matches every included router's routes on the way
    # (and the chosen router's twice): the most polled routes first, added to the app directly
    # so that each is matched once (service.direct_routes; docs/benchmarks.md, API).
    include_directly(app, evaluations.router)
    for module in DOCUMENT_ORDER:
        if module is not evaluations:
            app.include_router(module.router)
    install_dashboard(app)  # /ui: server-rendered pages, outside the OpenAPI document
    install_api_docs(app)
    # Outermost last: metrics time everything, including requests the body limit turns away.
    app.add_middleware(
        BodyLimitMiddleware,
        json_limit=settings.max_json_bytes,
        upload_limit=settings.max_upload_bytes,
        upload_paths=("/v1/policies", "/ui/policies"),
        body_timeout=settings.body_timeout_seconds,
    )
    app.add_middleware(SecurityHeadersMiddleware)
    app.add_middleware(MetricsMiddleware, metrics=request_metrics)
    return app
