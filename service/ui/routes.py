"""The dashboard under /ui: server-rendered pages over the same store, with the same per-owner
isolation as the API (every lookup is by the signed-in key's id; another key's evaluation is a
404 page). Actions (sign out, upload, start, cancel) are POSTs with a CSRF token, and each
ends in a redirect, so a reload never repeats one. Submissions go through the API's own route
functions, so a form is validated exactly like a JSON request."""

from __future__ import annotations

import json
import secrets
from collections.abc import Mapping
from http import HTTPStatus
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Form, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from harvest_core.attacks import ATTACKS
from harvest_core.evaluation.gate import describe_thresholds
from harvest_core.evaluation.junit import junit_xml
from harvest_core.evaluation.report import Report
from harvest_core.policies.bundle import ACTION_HEADS
from harvest_core.sim.scenario import PRESET_PREFIX, PRESETS
from harvest_wire.report import NOMINAL
from harvest_wire.schemas import EvaluationCreate
from service import tables
from service.auth import authenticate
from service.deps import Services
from service.errors import Problem, pydantic_errors
from service.routes.common import owned_rows, well_formed
from service.routes.evaluations import create_evaluation
from service.routes.policies import accept_policy, find_policy, upload_format_of
from service.ui import session as sessions
from service.ui.session import UiSession
from service.ui.views import compare_charts, evaluation_charts, headline, side_by_side
from service.verdicts import gate_passed
from service.views import public_of, summary_of
from workers.jobs import Job, JobStatus

HERE = Path(__file__).parent
templates = Jinja2Templates(directory=HERE / "templates")
router = APIRouter(prefix="/ui", include_in_schema=False)

FILTER_STATUSES = [s.value for s in JobStatus]
MAX_KEY_CHARS = 200  # an API key is far shorter (service.auth); longer is not one
MAX_NEXT_CHARS = 300


def _page(request: Request, name: str, ui: UiSession | None, code: int = 200, **context: Any) -> HTMLResponse:
    return templates.TemplateResponse(request, name, {"ui": ui, **context}, status_code=code)


def _signin(request: Request, back: str | None = None) -> RedirectResponse:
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


def _services(request: Request) -> Services:
    return request.app.state.services


def _owned_job(services: Services, ui: UiSession, evaluation_id: str) -> Job | None:
    return services.store.get(ui.owner, evaluation_id) if well_formed(evaluation_id) else None


def _not_found(request: Request, ui: UiSession, what: str) -> HTMLResponse:
    return _page(request, "error.html", ui, 404, title="Not found", detail=f"No {what} for this API key.")


def _bad_csrf(request: Request, ui: UiSession) -> HTMLResponse:
    return _page(request, "error.html", ui, 403, title="Forbidden", detail="Missing or wrong CSRF token.")


# ------------------------------------------------------------------ sign in and out


@router.get("", response_class=HTMLResponse)
def home(request: Request) -> Response:
    return RedirectResponse("/ui/evaluations", status_code=303)


@router.get("/signin", response_class=HTMLResponse)
def signin_page(request: Request, next: str = "/ui/evaluations") -> Response:
    return _page(request, "signin.html", None, next=_local(next), error=None)


@router.post("/signin", response_class=HTMLResponse)
def signin(
    request: Request,
    api_key: Annotated[str, Form()] = "",
    next: Annotated[str, Form()] = "/ui/evaluations",
) -> Response:
    services = _services(request)
    if not sessions.same_origin(request):
        return _page(request, "signin.html", None, 403, next=_local(next), error="Sign-in from another site refused.")
    if len(api_key) > MAX_KEY_CHARS:  # no key is this long: refused before any lookup
        return _page(request, "signin.html", None, 401, next=_local(next), error="Invalid or revoked API key.")
    owner = authenticate(services.db, api_key.strip())
    if owner is None:
        return _page(request, "signin.html", None, 401, next=_local(next), error="Invalid or revoked API key.")
    response = RedirectResponse(_local(next), status_code=303)
    sessions.set_cookie(response, request, sessions.new_session(services.db, owner))
    return response


@router.post("/signout")
def signout(request: Request, csrf: Annotated[str, Form()] = "") -> Response:
    db = _services(request).db
    ui = sessions.read_session(db, request)
    if ui is not None:
        if not sessions.csrf_ok(ui, csrf, request):
            return _bad_csrf(request, ui)
        sessions.end_session(db, ui.cookie)
    response = RedirectResponse("/ui/signin", status_code=303)
    sessions.clear_cookie(response)
    return response


def _local(path: str) -> str:
    # Only this dashboard's own pages: no open redirect to another site after sign-in.
    ok = path.startswith("/ui/") and not path.startswith("/ui//") and "\\" not in path and len(path) <= MAX_NEXT_CHARS
    return path if ok else "/ui/evaluations"


# ------------------------------------------------------------------ evaluations


@router.get("/evaluations", response_class=HTMLResponse)
def evaluations_page(
    request: Request,
    policy: Annotated[str, Query(max_length=64)] = "",
    status: Annotated[str, Query(max_length=16)] = "",
) -> Response:
    services = _services(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return _signin(request)
    wanted = JobStatus(status) if status in FILTER_STATUSES else None
    policy_id = policy.strip() or None
    jobs = (
        []
        if policy_id is not None and not well_formed(policy_id)
        else services.store.list(ui.owner, status=wanted, policy_id=policy_id, limit=200, with_result=False)
    )
    passed = gate_passed(services.db, ui.owner, jobs)
    items = [summary_of(j, passed.get(j.id)) for j in jobs]
    policies = owned_rows(services.db, tables.policies, ui.owner)(None, 200)
    live = any(not i.status.terminal for i in items)
    return _page(
        request,
        "evaluations.html",
        ui,
        items=items,
        policies=policies,
        policy=policy_id or "",
        status=status,
        statuses=FILTER_STATUSES,
        live=live,
    )


@router.get("/evaluations/{evaluation_id}", response_class=HTMLResponse)
def evaluation_page(request: Request, evaluation_id: str, attacked: int = -1) -> Response:
    services = _services(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return _signin(request)
    job = _owned_job(services, ui, evaluation_id)
    if job is None:
        return _not_found(request, ui, f"evaluation {evaluation_id!r}")
    evaluation = public_of(job)
    charts, conditions, rows = None, [], []
    if evaluation.result is not None:
        rows = headline(evaluation.result)
        conditions = evaluation.result.conditions
        # By default the strongest attack: the condition with the largest mean ECT.
        strongest = max(range(len(conditions)), key=lambda i: (conditions[i].ect.mean, i))
        pick = attacked if 0 <= attacked < len(conditions) else strongest
        charts = evaluation_charts(evaluation.result, job.payload.scenario, pick)
        attacked = pick
    return _page(
        request,
        "evaluation.html",
        ui,
        job=evaluation,
        charts=charts,
        conditions=conditions,
        attacked=attacked,
        headline=rows,
        names=_names(services, ui, job),
        label=lambda condition: condition.short_label,
        thresholds=describe_thresholds,
        live=not job.status.terminal,
        # A lattice policy's report carries its certified argmax margin (and flip rates).
        lattice=evaluation.result is not None and evaluation.result.certified_argmax_margin is not None,
    )


def _names(services: Services, ui: UiSession, job: Job) -> dict[str, str]:
    """What a person calls the evaluation's policy and scenario: the uploaded file's name and the
    scenario's own name (the ids are for machines)."""
    policy = find_policy(services, ui.owner, job.payload.policy_id)
    filename = policy.filename if policy is not None and policy.filename else job.payload.policy_id
    return {"policy": filename, "scenario": str(job.payload.scenario.get("name", job.payload.scenario_ref))}


@router.get("/evaluations/{evaluation_id}/report.json")
def report_download(request: Request, evaluation_id: str) -> Response:
    return _download(request, evaluation_id, "report")


@router.get("/evaluations/{evaluation_id}/junit.xml")
def junit_download(request: Request, evaluation_id: str) -> Response:
    return _download(request, evaluation_id, "junit")


def _download(request: Request, evaluation_id: str, kind: str) -> Response:
    services = _services(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return _signin(request)
    job = _owned_job(services, ui, evaluation_id)
    if job is None or job.result is None or (kind == "junit" and job.result.get("gate") is None):
        return _not_found(request, ui, f"{kind} for {evaluation_id!r}")
    if kind == "junit":
        body, media, name = junit_xml(job.result), "application/xml", f"{job.id}-junit.xml"
    else:
        body, media, name = (
            (json.dumps(job.result, indent=2) + "\n").encode(),
            "application/json",
            f"{job.id}-report.json",
        )
    return Response(body, media_type=media, headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.post("/evaluations/{evaluation_id}/cancel")
def cancel(request: Request, evaluation_id: str, csrf: Annotated[str, Form()] = "") -> Response:
    services = _services(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return _signin(request, f"/ui/evaluations/{evaluation_id}")
    if not sessions.csrf_ok(ui, csrf, request):
        return _bad_csrf(request, ui)
    if _owned_job(services, ui, evaluation_id) is None:
        return _not_found(request, ui, f"evaluation {evaluation_id!r}")
    services.store.request_cancel(ui.owner, evaluation_id)
    return RedirectResponse(f"/ui/evaluations/{evaluation_id}", status_code=303)


@router.get("/compare", response_class=HTMLResponse)
def compare_page(
    request: Request,
    a: Annotated[str, Query(max_length=64)] = "",
    b: Annotated[str, Query(max_length=64)] = "",
    c: Annotated[str, Query(max_length=64)] = "",
) -> Response:
    """Two evaluations side by side, or three with `c` (e.g. a plain, a smooth and a robust policy)."""
    services = _services(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return _signin(request)
    jobs = [_owned_job(services, ui, x) for x in ((a, b, c) if c else (a, b))]
    if any(j is None for j in jobs):
        return _not_found(request, ui, "evaluations with these ids")
    shown = [public_of(j) for j in jobs if j is not None]
    reports: list[tuple[str, Report]] = [
        (f"{e.id[-6:]} ({e.policy[-6:]})", e.result) for e in shown if e.result is not None
    ]
    if len(reports) < len(jobs):
        return _page(
            request,
            "error.html",
            ui,
            409,
            title="Not ready",
            detail="Every evaluation must have succeeded to be compared.",
        )
    return _page(
        request,
        "compare.html",
        ui,
        jobs=shown,
        names=[n for n, _ in reports],
        charts=compare_charts(reports),
        rows=side_by_side([r for _, r in reports]),
    )


# ------------------------------------------------------------------ upload and start


@router.get("/new", response_class=HTMLResponse)
def new_page(request: Request, uploaded: str = "") -> Response:
    services = _services(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return _signin(request)
    return _new(request, services, ui, uploaded=uploaded)


def _new(request: Request, services: Services, ui: UiSession, code: int = 200, **context: Any) -> HTMLResponse:
    context.setdefault("form", {})
    return _page(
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
    services = _services(request)
    ui = await run_in_threadpool(sessions.read_session, services.db, request)
    if ui is None:
        return _signin(request, "/ui/new")
    limit = services.settings.max_upload_bytes
    async with request.form(max_files=1, max_fields=4) as form:
        if not sessions.csrf_ok(ui, str(form.get("csrf", "")), request):
            return _bad_csrf(request, ui)
        file = form.get("file")
        if not isinstance(file, UploadFile):
            return await run_in_threadpool(
                _new, request, services, ui, 422, upload_error="Choose a .safetensors or .onnx file."
            )
        data, filename = await file.read(limit + 1), file.filename
        head = form.get("action_head")
        upload_format = upload_format_of(filename)
        # The form offers the head for ONNX files; a bundle names its own head.
        action_head = head if upload_format == "onnx" and head in ACTION_HEADS else "polar_clip"
    if len(data) > limit:
        return await run_in_threadpool(
            _new, request, services, ui, 413, upload_error=f"Over the limit of {limit} bytes."
        )
    try:
        row = await run_in_threadpool(accept_policy, services, ui.owner, data, filename, upload_format, action_head)
    except Problem as exc:
        return await run_in_threadpool(_new, request, services, ui, exc.status, upload_error=exc.detail)
    return RedirectResponse(f"/ui/new?uploaded={row.id}", status_code=303)


@router.post("/evaluations", response_class=HTMLResponse)
async def start(request: Request) -> Response:
    services = _services(request)
    ui = await run_in_threadpool(sessions.read_session, services.db, request)
    if ui is None:
        return _signin(request, "/ui/new")
    form = await request.form(max_files=0, max_fields=64)
    if not sessions.csrf_ok(ui, str(form.get("csrf", "")), request):
        return _bad_csrf(request, ui)
    fields = {k: str(v) for k, v in form.items() if k != "attacks"}
    fields["attacks"] = [str(a) for a in form.getlist("attacks")]
    try:
        body = EvaluationCreate.model_validate(_request_body(fields))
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


def _number(fields: dict[str, Any], name: str) -> float | None:
    text = str(fields.get(name, "")).strip()
    return float(text) if text else None  # blank: off


def _request_body(fields: dict[str, Any]) -> dict[str, Any]:
    """The form as the JSON body the API takes (ValueError for a number or JSON that is not one)."""
    body: dict[str, Any] = {
        "scenario": fields.get("scenario", ""),
        "policy": fields.get("policy", ""),
        "attacks": fields["attacks"],
        "epsilons": [float(e) for e in fields.get("epsilons", "").replace(",", " ").split()],
        "episodes": int(fields.get("episodes") or 100),
        "seed": int(fields.get("seed") or 0),
        "reference": fields.get("reference") == "on",
    }
    if text := str(fields.get("attack_settings", "")).strip():
        try:
            body["attack_settings"] = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f'attack settings are not JSON ({exc}); e.g. {{"pgd": {{"steps": 20}}}}') from None
    if attack := str(fields.get("radius_attack", "")).strip():
        radius: dict[str, Any] = {"attack": attack}
        for name in ("max_epsilon", "tolerance", "max_shift"):
            if (value := _number(fields, f"radius_{name}")) is not None:
                radius[name] = value
        body["radius"] = radius
    if fields.get("gate") == "on":
        gate: dict[str, Any] = {"use_ci_bound": fields.get("use_ci_bound") == "on"}
        for name in (
            "max_degradation",
            "min_completion_rate",
            "max_ect",
            "max_optimality_gap",
            "max_certified_action_shift",
        ):
            if (value := _number(fields, name)) is not None:
                gate[name] = value
        body["gate"] = gate
    return body


def install(app: Any) -> None:
    """Mount the dashboard and its static files (a stylesheet; no script, no CDN)."""
    from fastapi.staticfiles import StaticFiles

    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=HERE / "static"), name="ui-static")
