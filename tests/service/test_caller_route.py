"""CallerRoute (service.caller_route) serves only the signatures it can serve as FastAPI would:
any other is refused when the route is built, and the one it serves answers as before (the
API's GET tests, tests/service/test_api_polling.py, check the bodies)."""

from __future__ import annotations

from typing import Annotated

import pytest
from fastapi import APIRouter, Query, Response

from service.caller_route import CallerRoute
from service.deps import AuthenticatedCaller, CurrentOwner
from service.routes import evaluations


async def _fine(thing_id: str, caller: AuthenticatedCaller) -> Response:
    return Response(f"{thing_id} {caller.owner}")


async def _query(thing_id: str, caller: AuthenticatedCaller, limit: Annotated[int, Query()] = 1) -> Response:
    return Response("")


async def _owner_only(thing_id: str, owner: CurrentOwner) -> Response:
    return Response("")


async def _int_id(thing_id: int, caller: AuthenticatedCaller) -> Response:
    return Response("")


def _sync(thing_id: str, caller: AuthenticatedCaller) -> Response:
    return Response("")


async def _model(thing_id: str, caller: AuthenticatedCaller) -> dict[str, str]:
    return {"owner": caller.owner}


def _route(endpoint: object) -> None:
    APIRouter().add_api_route("/things/{thing_id}", endpoint, methods=["GET"], route_class_override=CallerRoute)


def test_the_signature_it_serves_is_accepted() -> None:
    _route(_fine)
    route = next(r for r in evaluations.router.routes if getattr(r, "name", "") == "get_evaluation")
    assert isinstance(route, CallerRoute)


@pytest.mark.parametrize(
    ("endpoint", "why"),
    [
        (_query, r"takes \['limit'\]"),
        (_owner_only, "exactly one dependency, AuthenticatedCaller"),
        (_int_id, "path parameters as str"),
        (_sync, "must be async def"),
        (_model, "must return a Response"),
    ],
)
def test_any_other_signature_is_refused_when_the_route_is_built(endpoint: object, why: str) -> None:
    with pytest.raises(TypeError, match=why):
        _route(endpoint)
