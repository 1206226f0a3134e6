"""Uploading a policy and starting an evaluation from the dashboard's form: each submission goes
through the API's own route function (service.routes), so a form is validated like a JSON request."""

from __future__ import annotations

import secrets
from typing import Any

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from harvest_core.attacks import ATTACKS
from harvest_core.policies.bundle import ACTION_HEADS
from harvest_core.sim.scenario import PRESET_PREFIX, PRESETS
from harvest_wire.report import NOMINAL
from harvest_wire.schemas import EvaluationCreate
from service import tables
from service.deps import Services
from service.errors import Problem, pydantic_errors
from service.routes.common import owned_rows
from service.routes.evaluations import create_evaluation
from service.routes.policies import accept_policy, check_tags, upload_format_of
from service.ui import session as sessions
from service.ui.form_body import request_body
from service.ui.pages import (
    bad_csrf,
    page,
    router,
    services_of,
    to_signin,
)
from service.ui.session import UiSession


@router.get("/new", response_class=HTMLResponse)
def new_page(request: Request, uploaded: str = "") -> Response:
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
    return _new(request, services, ui, uploaded=uploaded)


def _new(request: Request, services: Services, ui: UiSession, code: int = 200, **context: Any) -> HTMLResponse:
    context.setdefault("form", {})
    context.setdefault("upload_form", {})
    return page(
        request,
        "new.html",
        ui,
        code,
        policies=owned_rows(services.db, tables.policies, ui.owner)(None, 200),
        scenarios=[PRESET_PREFIX + n for n in PRESETS]
        + [r.id for r in owned_rows(services.db, tables.scenarios, ui.owner)(None, 200)],
        attacks=sorted(a for a in ATTACKS if a != NOMINAL),
        idempotency_key=secrets.token_urlsafe(16),
        **context,
    )


@router.post("/policies", response_class=HTMLResponse)
async def upload(request: Request) -> Response:
    services = services_of(request)
    ui = await run_in_threadpool(sessions.read_session, services.db, request)
    if ui is None:
        return to_signin(request, "/ui/new")
    limit = services.settings.max_upload_bytes
    async with request.form(max_files=1, max_fields=6) as form:
        if not sessions.csrf_ok(ui, str(form.get("csrf", "")), request):
            return bad_csrf(request, ui)
        file = form.get("file")
        if not isinstance(file, UploadFile):
            return await run_in_threadpool(
                _new, request, services, ui, 422, upload_error="Choose a .safetensors or .onnx file."
            )
        data, filename = await file.read(limit + 1), file.filename
        head = form.get("action_head")
        # Blank fields are "no tag"; the rest is checked as the API checks it.
        typed = {k: str(form.get(k) or "").strip() for k in ("name", "version")}
        upload_format = upload_format_of(filename)
        # The form offers the head for ONNX files; a bundle names its own head.
        action_head = head if upload_format == "onnx" and head in ACTION_HEADS else "polar_clip"
    if len(data) > limit:
        return await run_in_threadpool(
            _new, request, services, ui, 413, upload_error=f"Over the limit of {limit} bytes."
        )
    try:
        tags = check_tags(typed["name"] or None, typed["version"] or None)
        row = await run_in_threadpool(
            accept_policy, services, ui.owner, data, filename, upload_format, action_head, tags
        )
    except Problem as exc:
        return await run_in_threadpool(
            _new, request, services, ui, exc.status, upload_error=exc.detail, upload_form=typed
        )
    return RedirectResponse(f"/ui/new?uploaded={row.id}", status_code=303)


@router.post("/evaluations", response_class=HTMLResponse)
async def start(request: Request) -> Response:
    services = services_of(request)
    ui = await run_in_threadpool(sessions.read_session, services.db, request)
    if ui is None:
        return to_signin(request, "/ui/new")
    form = await request.form(max_files=0, max_fields=64)
    if not sessions.csrf_ok(ui, str(form.get("csrf", "")), request):
        return bad_csrf(request, ui)
    fields = {k: str(v) for k, v in form.items() if k != "attacks"}
    fields["attacks"] = [str(a) for a in form.getlist("attacks")]
    try:
        body = EvaluationCreate.model_validate(request_body(fields))
        key = fields.get("idempotency_key", "")[:255] or None  # the API's header limit
        job = await run_in_threadpool(create_evaluation, body, ui.owner, services, Response(), key)
    except ValidationError as exc:
        errors = [f"{e.field}: {e.msg}" for e in pydantic_errors(exc, ["body"])]
        return await run_in_threadpool(
            _new, request, services, ui, 422, form=fields, start_error="Invalid request.", field_errors=errors
        )
    except (ValueError, Problem) as exc:
        detail = exc.detail if isinstance(exc, Problem) else str(exc)
        errors = [f"{e.field}: {e.msg}" for e in (exc.errors or [])] if isinstance(exc, Problem) else []
        status = exc.status if isinstance(exc, Problem) else 422
        return await run_in_threadpool(
            _new, request, services, ui, status, form=fields, start_error=detail, field_errors=errors
        )
    return RedirectResponse(f"/ui/evaluations/{job.id}", status_code=303)
