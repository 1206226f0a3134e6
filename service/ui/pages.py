"""The dashboard's router and templates, and what every page of it uses: rendering a page, the
redirect to sign in, the error pages, the signed-in owner's evaluation."""

from __future__ import annotations

from collections.abc import Mapping
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import quote

from fastapi import APIRouter, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates

from service.deps import Services
from service.routes.common import well_formed
from service.ui.session import UiSession
from workers.jobs import Job

HERE = Path(__file__).parent
templates = Jinja2Templates(directory=HERE / "templates")
router = APIRouter(prefix="/ui", include_in_schema=False)


def page(request: Request, name: str, ui: UiSession | None, code: int = 200, **context: Any) -> HTMLResponse:
    return templates.TemplateResponse(request, name, {"ui": ui, **context}, status_code=code)


def to_signin(request: Request, back: str | None = None) -> RedirectResponse:
    """To the sign-in page, which then leads to `back` (a page: the action of a POST cannot be
    repeated by a redirect), by default the page asked for."""
    return RedirectResponse(f"/ui/signin?next={quote(back or request.url.path, safe='/')}", status_code=303)


def error_page(request: Request, status: int, detail: str, headers: Mapping[str, str]) -> Response:
    """Any error under /ui (a malformed form or query, an unknown page, the database away) as a
    page of the dashboard, not as the API's problem document (service.errors.install)."""
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = "Error"
    return templates.TemplateResponse(
        request, "error.html", {"ui": None, "title": title, "detail": detail}, status_code=status, headers=dict(headers)
    )


def services_of(request: Request) -> Services:
    return request.app.state.services


def owned_job(services: Services, ui: UiSession, evaluation_id: str) -> Job | None:
    return services.store.get(ui.owner, evaluation_id) if well_formed(evaluation_id) else None


def not_found(request: Request, ui: UiSession, what: str) -> HTMLResponse:
    return page(request, "error.html", ui, 404, title="Not found", detail=f"No {what} for this API key.")


def bad_csrf(request: Request, ui: UiSession) -> HTMLResponse:
    return page(request, "error.html", ui, 403, title="Forbidden", detail="Missing or wrong CSRF token.")
