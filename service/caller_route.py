"""A route for the most polled reads: its parameters (path strings and the authenticated
caller) are taken from the request directly, not by FastAPI's dependency solver, which on
GET /v1/evaluations/{id} cost more than the route's own work (docs/benchmarks.md, API).

The route is declared as any other (`route_class=CallerRoute`): FastAPI still reads the
endpoint's signature for the OpenAPI document, and the route checks, when it is built, that the
signature is one it can serve exactly as FastAPI would: only `str` path parameters, the one
`AuthenticatedCaller` dependency, no query, header, cookie or body parameter, and an `async`
endpoint returning a Response (so there is no response model to apply). Any other signature is
refused there (TypeError at import), never served differently. The caller is resolved by the
same BearerCaller as on every other route (401 before the endpoint runs, as FastAPI orders it);
`app.dependency_overrides` is not consulted for it."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request, Response

from service.deps import BearerCaller
from service.json_body import JSONRoute


class CallerRoute(JSONRoute):
    """An APIRoute whose endpoint takes `str` path parameters and an AuthenticatedCaller only."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        path_names, caller_name, bearer = _direct_parameters(self)
        endpoint = self.endpoint

        async def handler(request: Request) -> Response:
            caller = await bearer(request)
            values = request.path_params
            return await endpoint(**{name: values[name] for name in path_names}, **{caller_name: caller})

        return handler


def _direct_parameters(route: JSONRoute) -> tuple[tuple[str, ...], str, BearerCaller]:
    """(path parameter names, the caller parameter's name, its BearerCaller), or TypeError
    naming what FastAPI would have to solve instead."""
    dependant, where = route.dependant, f"route {route.name!r} ({route.path})"
    extra = dependant.query_params or dependant.header_params or dependant.cookie_params or dependant.body_params
    if extra or route.body_field is not None:
        raise TypeError(f"{where} takes {[p.name for p in extra] or 'a body'}: CallerRoute serves path and caller only")
    special = (
        dependant.request_param_name,
        dependant.response_param_name,
        dependant.background_tasks_param_name,
        dependant.http_connection_param_name,
        dependant.security_scopes_param_name,
    )
    if any(special):
        raise TypeError(f"{where} takes {[s for s in special if s]}: CallerRoute serves path and caller only")
    if any(p.field_info.annotation is not str for p in dependant.path_params):
        raise TypeError(f"{where}: CallerRoute passes path parameters as str, unconverted")
    callers = [d for d in dependant.dependencies if isinstance(d.call, BearerCaller)]
    if len(dependant.dependencies) != 1 or len(callers) != 1 or callers[0].dependencies:
        raise TypeError(f"{where}: CallerRoute needs exactly one dependency, AuthenticatedCaller")
    if not inspect.iscoroutinefunction(route.endpoint):
        raise TypeError(f"{where}: CallerRoute runs the endpoint on the event loop, so it must be async def")
    if inspect.signature(route.endpoint).return_annotation not in (Response, "Response"):
        raise TypeError(f"{where}: CallerRoute sends what the endpoint returns, so it must return a Response")
    caller = callers[0]
    return tuple(p.name for p in dependant.path_params), str(caller.name), caller.call
