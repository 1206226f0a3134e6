"""`include_directly(app, router)`: a router's routes added to the app itself, in their order,
instead of `app.include_router(router)`.

FastAPI keeps an included router as one route of the app, and a request goes through it twice:
once to find which router holds a match and again inside it to pick the route, each time over
the router's routes with its bookkeeping in the request's scope. On the most polled route (GET
/v1/evaluations/{id}) that matching was the largest part of what harvest spends over a bare
route (docs/benchmarks.md, API). Added directly, each route is matched once, as Starlette
matches a plain route list.

Nothing else changes: the routes are the ones the inclusion would give the app (the router's
prefix, tags, responses, dependencies and callbacks are already in each of its routes; its
defaults are resolved here as the inclusion resolves them, and then the app's), in the same
place in the matching order, so a request finds the same route, the same 404 or the same 405,
and the OpenAPI document is byte for byte the same (tests/service/test_direct_routes.py).
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI
from fastapi.routing import APIRoute
from fastapi.utils import get_value_or_default


def include_directly(app: FastAPI, router: APIRouter) -> None:
    """Add `router`'s routes to `app` after its current ones, as `app.include_router(router)`
    would serve them. TypeError for what an inclusion would do that this does not: a route
    other than an APIRoute (a nested router, a mount, a websocket), the router's own startup,
    shutdown or lifespan, its own body-size or form limits."""
    for route in router.routes:
        if not isinstance(route, APIRoute):
            raise TypeError(f"include_directly: {route!r} is not an APIRoute")
    plain = APIRouter()
    if router.on_startup or router.on_shutdown or type(router.lifespan_context) is not type(plain.lifespan_context):
        raise TypeError("include_directly: the router has startup, shutdown or lifespan handlers")
    if router.max_body_size is not None or router.form_limits:
        raise TypeError("include_directly: the router sets body-size or form limits")
    for route in router.routes:
        app.router.add_api_route(
            route.path,
            route.endpoint,
            response_model=route.response_model,
            status_code=route.status_code,
            tags=route.tags,
            dependencies=route.dependencies,
            summary=route.summary,
            description=route.description,
            response_description=route.response_description,
            responses=route.responses,
            deprecated=route.deprecated,
            methods=route.methods,
            operation_id=route.operation_id,
            response_model_include=route.response_model_include,
            response_model_exclude=route.response_model_exclude,
            response_model_by_alias=route.response_model_by_alias,
            response_model_exclude_unset=route.response_model_exclude_unset,
            response_model_exclude_defaults=route.response_model_exclude_defaults,
            response_model_exclude_none=route.response_model_exclude_none,
            include_in_schema=route.include_in_schema,
            response_class=get_value_or_default(route.response_class, router.default_response_class),
            name=route.name,
            route_class_override=type(route),
            callbacks=route.callbacks,
            openapi_extra=route.openapi_extra,
            generate_unique_id_function=get_value_or_default(
                route.generate_unique_id_function, router.generate_unique_id_function
            ),
            strict_content_type=get_value_or_default(route.strict_content_type, router.strict_content_type),
            max_body_size=route.max_body_size,
        )
