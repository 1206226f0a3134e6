"""The dashboard's evaluations: the list, one evaluation's page and downloads, cancel, and
two or three side by side."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import Form, Query, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse

from harvest_core.evaluation.gate import describe_thresholds
from harvest_core.evaluation.junit import junit_xml
from harvest_core.evaluation.report import Report
from service import tables
from service.deps import Services
from service.routes.common import owned_rows, well_formed
from service.routes.policies import find_policy
from service.ui import session as sessions
from service.ui.pages import (
    bad_csrf,
    not_found,
    owned_job,
    page,
    router,
    services_of,
    to_signin,
)
from service.ui.session import UiSession
from service.ui.views import compare_charts, evaluation_charts, headline, side_by_side
from service.verdicts import gate_passed
from service.views import public_of, summary_of
from workers.jobs import Job, JobStatus

FILTER_STATUSES = [s.value for s in JobStatus]


@router.get("/evaluations", response_class=HTMLResponse)
def evaluations_page(
    request: Request,
    policy: Annotated[str, Query(max_length=64)] = "",
    status: Annotated[str, Query(max_length=16)] = "",
) -> Response:
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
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
    return page(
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
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
    job = owned_job(services, ui, evaluation_id)
    if job is None:
        return not_found(request, ui, f"evaluation {evaluation_id!r}")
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
    return page(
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
    names = {"policy": filename, "scenario": str(job.payload.scenario.get("name", job.payload.scenario_ref))}
    if policy is not None and policy.name is not None:  # its tags: the history page's name
        names.update(name=policy.name, version=policy.version or "")
    return names


@router.get("/evaluations/{evaluation_id}/report.json")
def report_download(request: Request, evaluation_id: str) -> Response:
    return _download(request, evaluation_id, "report")


@router.get("/evaluations/{evaluation_id}/junit.xml")
def junit_download(request: Request, evaluation_id: str) -> Response:
    return _download(request, evaluation_id, "junit")


def _download(request: Request, evaluation_id: str, kind: str) -> Response:
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
    job = owned_job(services, ui, evaluation_id)
    if job is None or job.result is None or (kind == "junit" and job.result.get("gate") is None):
        return not_found(request, ui, f"{kind} for {evaluation_id!r}")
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
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request, f"/ui/evaluations/{evaluation_id}")
    if not sessions.csrf_ok(ui, csrf, request):
        return bad_csrf(request, ui)
    if owned_job(services, ui, evaluation_id) is None:
        return not_found(request, ui, f"evaluation {evaluation_id!r}")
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
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
    jobs = [owned_job(services, ui, x) for x in ((a, b, c) if c else (a, b))]
    if any(j is None for j in jobs):
        return not_found(request, ui, "evaluations with these ids")
    shown = [public_of(j) for j in jobs if j is not None]
    reports: list[tuple[str, Report]] = [
        (f"{e.id[-6:]} ({e.policy[-6:]})", e.result) for e in shown if e.result is not None
    ]
    if len(reports) < len(jobs):
        return page(
            request,
            "error.html",
            ui,
            409,
            title="Not ready",
            detail="Every evaluation must have succeeded to be compared.",
        )
    return page(
        request,
        "compare.html",
        ui,
        jobs=shown,
        names=[n for n, _ in reports],
        charts=compare_charts(reports),
        rows=side_by_side([r for _, r in reports]),
    )
