"""include_directly (service.direct_routes) serves a router as app.include_router would: the same
OpenAPI document and the same answers, 404s and 405s included; what it cannot copy is refused."""

from __future__ import annotations

from typing import Annotated

import pytest
from fastapi import APIRouter, Depends, FastAPI, Header, Response
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from pydantic import BaseModel

from service.direct_routes import include_directly
from service.main import create_app
from service.routes import evaluations


class Thing(BaseModel):
    id: str
    size: int = 0


class ThingRoute(APIRoute):
    """A route class of the router's own, which the app's copy must keep."""


def _tag(x_tag: Annotated[str | None, Header()] = None) -> str | None:
    return x_tag


def _router() -> APIRouter:
    router = APIRouter(
        prefix="/things",
        tags=["things"],
        responses={401: {"description": "no key"}},
        dependencies=[Depends(_tag)],
        route_class=ThingRoute,
    )

    @router.post("/check", status_code=200, response_model=Thing, summary="check one")
    def check(thing: Thing) -> Thing:
        return thing

    @router.post("", status_code=201, response_model=Thing, responses={409: {"description": "taken"}})
    def create(thing: Thing) -> Thing:
        return thing

    @router.get("/{thing_id}", response_model=Thing, name="get_thing", tags=["reads"])
    def get(thing_id: str) -> Thing:
        return Thing(id=thing_id)

    @router.delete("/{thing_id}", status_code=204, deprecated=True)
    def delete(thing_id: str) -> Response:
        return Response(status_code=204)

    return router


def _app(direct: bool) -> FastAPI:
    app = FastAPI(generate_unique_id_function=lambda route: route.name)
    router = _router()
    if direct:
        include_directly(app, router)
    else:
        app.include_router(router)

    @app.get("/after/{x}")
    def after(x: str) -> dict[str, str]:
        return {"x": x}

    return app


REQUESTS = [
    ("GET", "/things/a", None),
    ("GET", "/things/check", None),  # the GET route: "check" is an id there
    ("PUT", "/things/check", None),  # 405: the first route of the path (POST) names its method
    ("PATCH", "/things/a", None),
    ("DELETE", "/things/a", None),
    ("POST", "/things/check", {"id": "x", "size": 2}),
    ("POST", "/things/check", {"size": "big"}),  # 422
    ("POST", "/things", {"id": "y"}),
    ("GET", "/things", None),  # 405: POST only
    ("GET", "/things/a/b", None),  # 404
    ("GET", "/things/a/", None),  # redirect_slashes
    ("GET", "/after/z", None),
]


def test_the_document_and_every_answer_are_those_of_include_router() -> None:
    included, direct = _app(direct=False), _app(direct=True)
    assert direct.openapi() == included.openapi()
    with TestClient(included) as a, TestClient(direct) as b:
        for method, path, body in REQUESTS:
            got = [c.request(method, path, json=body, follow_redirects=False) for c in (a, b)]
            assert got[1].status_code == got[0].status_code, (method, path)
            assert got[1].content == got[0].content, (method, path)
            assert got[1].headers.get("allow") == got[0].headers.get("allow"), (method, path)
            assert got[1].headers.get("location") == got[0].headers.get("location"), (method, path)
    assert all(type(r) is ThingRoute for r in direct.router.routes if getattr(r, "path", "").startswith("/things"))


def test_the_api_matches_the_evaluations_routes_first_and_once() -> None:
    app = create_app()
    paths = [(r.path, tuple(sorted(r.methods))) for r in app.router.routes if isinstance(r, APIRoute)]
    ours = [(r.path, tuple(sorted(r.methods))) for r in evaluations.router.routes]
    assert paths[: len(ours)] == ours
    assert app.router.routes[0].path == "/openapi.json"  # FastAPI's own route, ahead as before


def test_what_it_cannot_copy_is_refused() -> None:
    nested = APIRouter()
    nested.include_router(_router())
    with pytest.raises(TypeError, match="is not an APIRoute"):
        include_directly(FastAPI(), nested)
    with_startup = APIRouter(on_startup=[lambda: None])
    with pytest.raises(TypeError, match="startup, shutdown or lifespan"):
        include_directly(FastAPI(), with_startup)
    with pytest.raises(TypeError, match="body-size or form limits"):
        include_directly(FastAPI(), APIRouter(max_body_size=10))
