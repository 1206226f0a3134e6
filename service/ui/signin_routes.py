"""Signing in to the dashboard with an API key, and out (service.ui.session keeps the sessions)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Form, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse

from service.auth import authenticate
from service.ui import session as sessions
from service.ui.pages import (
    bad_csrf,
    page,
    router,
    services_of,
)

MAX_KEY_CHARS = 200  # an API key is far shorter (service.auth); longer is not one
MAX_NEXT_CHARS = 300


@router.get("", response_class=HTMLResponse)
def home(request: Request) -> Response:
    return RedirectResponse("/ui/evaluations", status_code=303)


@router.get("/signin", response_class=HTMLResponse)
def signin_page(request: Request, next: str = "/ui/evaluations") -> Response:
    return page(request, "signin.html", None, next=_local(next), error=None)


@router.post("/signin", response_class=HTMLResponse)
def signin(
    request: Request,
    api_key: Annotated[str, Form()] = "",
    next: Annotated[str, Form()] = "/ui/evaluations",
) -> Response:
    services = services_of(request)
    if not sessions.same_origin(request):
        return page(request, "signin.html", None, 403, next=_local(next), error="Sign-in from another site refused.")
    if len(api_key) > MAX_KEY_CHARS:  # no key is this long: refused before any lookup
        return page(request, "signin.html", None, 401, next=_local(next), error="Invalid or revoked API key.")
    owner = authenticate(services.db, api_key.strip())
    if owner is None:
        return page(request, "signin.html", None, 401, next=_local(next), error="Invalid or revoked API key.")
    response = RedirectResponse(_local(next), status_code=303)
    sessions.set_cookie(response, request, sessions.new_session(services.db, owner))
    return response


@router.post("/signout")
def signout(request: Request, csrf: Annotated[str, Form()] = "") -> Response:
    db = services_of(request).db
    ui = sessions.read_session(db, request)
    if ui is not None:
        if not sessions.csrf_ok(ui, csrf, request):
            return bad_csrf(request, ui)
        sessions.end_session(db, ui.cookie)
    response = RedirectResponse("/ui/signin", status_code=303)
    sessions.clear_cookie(response)
    return response


def _local(path: str) -> str:
    # Only this dashboard's own pages: no open redirect to another site after sign-in.
    ok = path.startswith("/ui/") and not path.startswith("/ui//") and "\\" not in path and len(path) <= MAX_NEXT_CHARS
    return path if ok else "/ui/evaluations"
