"""The dashboard's policies: the list (name, version, file), one name's history over its versions
(service.ui.history), and an evaluation's per-episode CSV, read through the API's own function
(service.routes.episodes), with the same owner check."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, StreamingResponse

from harvest_core.evaluation.report import Report
from harvest_wire.policy import MAX_POLICY_NAME_CHARS, POLICY_NAME_PATTERN
from service import tables
from service.deps import Services
from service.errors import Problem
from service.routes.common import owned_rows
from service.routes.episodes import CSV_MEDIA_TYPE, AttackQuery, EpsilonQuery, csv_chunks, episode_tables
from service.ui import history
from service.ui import session as sessions
from service.ui.pages import page, router, services_of, to_signin
from service.ui.session import UiSession
from service.views import timestamp
from workers.jobs import JobStatus

MAX_POLICIES = 200  # the page lists this many, newest first (as the upload form does)


@router.get("/policies", response_class=HTMLResponse)
def policies_page(request: Request) -> Response:
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
    rows = owned_rows(services.db, tables.policies, ui.owner)(None, MAX_POLICIES)
    return page(
        request, "policies.html", ui, policies=rows, when=lambda row: f"{timestamp(row.created_at):%Y-%m-%d %H:%M}"
    )


NamePath = Annotated[str, Path(max_length=MAX_POLICY_NAME_CHARS, pattern=POLICY_NAME_PATTERN)]


@router.get("/history/{name}", response_class=HTMLResponse)
def history_page(request: Request, name: NamePath, scenario: Annotated[str, Query(max_length=300)] = "") -> Response:
    """One policy name over its versions, on one scenario (default: that of the newest succeeded
    evaluation of any of its versions)."""
    services = services_of(request)
    ui = sessions.read_session(services.db, request)
    if ui is None:
        return to_signin(request)
    found = _versions(services, ui, name, scenario.strip() or None)
    if found is None:
        return page(
            request, "error.html", ui, 404, title="Not found", detail=f"No policy named {name!r} for this API key."
        )
    versions, shown, scenarios = found
    ordered = history.in_order(versions)
    evaluated = [v for v in ordered if v.report is not None]
    return page(
        request,
        "history.html",
        ui,
        policy_name=name,
        scenario=shown,
        scenarios=scenarios,
        rows=history.rows(ordered),
        epsilons=history.epsilons_of(ordered),
        charts=history.charts(ordered) if evaluated else None,
    )


def _versions(
    services: Services, ui: UiSession, name: str, scenario: str | None
) -> tuple[list[history.Version], str | None, list[str]] | None:
    """The name's policies with the newest succeeded evaluation of each on the scenario shown,
    that scenario, and every scenario any of them was evaluated on; None: no policy has the name."""
    policies = owned_rows(services.db, tables.policies, ui.owner, tables.policies.c.name == name)(None, MAX_POLICIES)
    if not policies:
        return None
    done = {
        p.id: services.store.list(ui.owner, status=JobStatus.SUCCEEDED, policy_id=p.id, limit=50, with_result=False)
        for p in policies
    }
    newest_first = sorted((j for jobs in done.values() for j in jobs), key=lambda j: j.id, reverse=True)
    scenarios = list(dict.fromkeys(j.payload.scenario_ref for j in newest_first))
    shown = scenario if scenario is not None else (scenarios[0] if scenarios else None)
    versions = []
    for p in policies:
        job = next((j for j in done[p.id] if j.payload.scenario_ref == shown), None)
        full = None if job is None else services.store.get(ui.owner, job.id)
        report = None if full is None or full.result is None else Report.model_validate(full.result)
        versions.append(history.Version(p.id, p.version, p.filename, None if job is None else job.id, report))
    return versions, shown, scenarios


@router.get("/evaluations/{evaluation_id}/episodes.csv")
async def episodes_download(
    request: Request, evaluation_id: str, attack: AttackQuery = None, epsilon: EpsilonQuery = None
) -> Response:
    services = services_of(request)
    ui = await run_in_threadpool(sessions.read_session, services.db, request)
    if ui is None:
        return to_signin(request)
    try:
        found_id, tables_ = await run_in_threadpool(episode_tables, services, ui.owner, evaluation_id, attack, epsilon)
    except Problem as exc:
        title = "Not found" if exc.status == 404 else "Not available"
        return page(request, "error.html", ui, exc.status, title=title, detail=exc.detail)
    which = ""
    if attack is not None or epsilon is not None:
        which = f"-{attack or 'all'}-{'all' if epsilon is None else format(epsilon, 'g')}"
    headers = {"Content-Disposition": f'attachment; filename="{found_id}{which}-episodes.csv"'}
    return StreamingResponse(csv_chunks(tables_), media_type=CSV_MEDIA_TYPE, headers=headers)
