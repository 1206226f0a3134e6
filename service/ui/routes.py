"""The dashboard under /ui: server-rendered pages over the same store, with the same per-owner
isolation as the API (every lookup is by the signed-in key's id; another key's evaluation is a
404 page). Actions (sign out, upload, start, cancel) are POSTs with a CSRF token, and each
ends in a redirect, so a reload never repeats one. Submissions go through the API's own route
functions, so a form is validated exactly like a JSON request."""

from __future__ import annotations

from typing import Any

# Imported for what importing does: each module adds its pages to the one router (service.ui.pages).
from service.ui import evaluation_routes, history_routes, new_routes, signin_routes  # noqa: F401
from service.ui.pages import HERE, error_page, router

__all__ = ["error_page", "install", "router"]


def install(app: Any) -> None:
    """Mount the dashboard and its static files (a stylesheet; no script, no CDN)."""
    from fastapi.staticfiles import StaticFiles

    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=HERE / "static"), name="ui-static")
