"""RFC 9457 problem details for every error the API returns, from a bad field to an unknown
route, so a client needs one error parser and a person always gets a `detail` to act on."""

from __future__ import annotations

import errno
import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from sqlalchemy.exc import DBAPIError, SQLAlchemyError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.responses import Response
from starlette.routing import Match

from harvest_core.errors import HarvestError, location
from harvest_wire.problems import PROBLEM_JSON as PROBLEM_JSON
from harvest_wire.problems import FieldError as FieldError
from harvest_wire.problems import ProblemDetail as ProblemDetail

log = logging.getLogger("harvest.service")

# nginx's "client closed request": nobody reads this answer; it is for logs and metrics, which
# must not count a client hanging up as a server error.
CLIENT_CLOSED_REQUEST = 499


class Problem(Exception):
    """Raise from a route to answer with a problem document."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        errors: Sequence[FieldError] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.errors = list(errors) if errors is not None else None
        self.headers = dict(headers or {})


def field_error(loc: Sequence[str | int], msg: str, type_: str = "value_error") -> FieldError:
    return FieldError(loc=list(loc), field=location(loc), msg=msg, type=type_)


def invalid_request(errors: Sequence[FieldError]) -> Problem:
    """A 422 naming each offending field, the first three in the detail too."""
    return Problem(422, f"invalid request: {_summary(errors)}", errors=errors)


def pydantic_errors(exc: ValidationError, prefix: Sequence[str | int] = ()) -> list[FieldError]:
    """A pydantic ValidationError's errors as FieldErrors, their paths under `prefix`."""
    return [_from_pydantic(e, prefix) for e in exc.errors(include_url=False)]


def core_problem(exc: HarvestError, *loc: str | int, status: int = 422) -> Problem:
    """The core's input error (one line, and the path of its field below `loc`) as a
    problem whose `errors` names that field, e.g. body.gate.max_ect."""
    message = str(exc)
    return Problem(status, message, errors=[field_error([*loc, *exc.loc], message, exc.type)])


@contextmanager
def core_errors_at(*loc: str | int) -> Iterator[None]:
    """The core's input errors raised inside become a 422 naming their field under `loc`,
    e.g. core_errors_at("body") around the core's check of the whole request."""
    try:
        yield
    except HarvestError as exc:
        raise core_problem(exc, *loc) from None


def problem_response(
    request: Request,
    status: int,
    detail: str,
    *,
    errors: Sequence[FieldError] | None = None,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    body = ProblemDetail(
        title=_title(status), status=status, detail=detail, instance=request.url.path, errors=errors
    ).model_dump(exclude_none=True)
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=dict(headers or {}))


def _title(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def _summary(errors: Sequence[FieldError]) -> str:
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return "; ".join(f"{e.field}: {e.msg}" for e in errors[:3]) + more


_STATUS_DETAIL = {
    404: "no such resource (or it belongs to another API key)",
    405: "method not allowed on this resource",
}


# What a client is told to wait before retrying when the database is away (a restart takes
# about a second; a failover, longer) or the storage is full (until an operator frees some).
DATABASE_RETRY_AFTER_S = 5
STORAGE_RETRY_AFTER_S = 60
SQLITE_IOERR, SQLITE_FULL = 10, 13  # primary result codes (the low byte of extended ones)
PG_DISK_FULL = "53100"  # PostgreSQL's SQLSTATE disk_full
_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def storage_full(exc: BaseException) -> bool:
    """The write failed because the disk (or the quota) is full: SQLite's SQLITE_FULL, or an
    OSError ENOSPC/EDQUOT from a file (a blob, a spooled upload)."""
    if isinstance(exc, DBAPIError):
        code = getattr(exc.orig, "sqlite_errorcode", None)
        if (code is not None and code & 0xFF == SQLITE_FULL) or getattr(exc.orig, "sqlstate", None) == PG_DISK_FULL:
            return True
        return isinstance(exc.orig, OSError) and exc.orig.errno in _FULL_ERRNOS
    return isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS


def unavailable(exc: BaseException, disk_full: bool = False) -> Problem | None:
    """The problem that a failure of the server's storage is (507 full, 503 database away), or
    None for an error that is a bug (a constraint violated, bad SQL): those stay 500s.
    `disk_full`: a filesystem the server writes is full now (SQLite reports a write that found
    no room as SQLITE_FULL or, depending on which file it was writing, as a disk I/O error)."""
    io_error = isinstance(exc, OSError) or (
        isinstance(exc, DBAPIError) and (getattr(exc.orig, "sqlite_errorcode", 0) or 0) & 0xFF == SQLITE_IOERR
    )
    if storage_full(exc) or (disk_full and io_error):
        return Problem(
            507,
            "the server's storage is full: nothing was saved; retry later (its operator has to free space)",
            headers={"Retry-After": str(STORAGE_RETRY_AFTER_S)},
        )
    away = isinstance(exc, PoolTimeout) or (
        isinstance(exc, DBAPIError)
        and (exc.connection_invalidated or type(exc).__name__ in ("OperationalError", "InterfaceError"))
    )
    if away:
        return Problem(
            503,
            f"the database is unavailable (restarting or unreachable): retry in {DATABASE_RETRY_AFTER_S} s",
            headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)},
        )
    return None


# How a path outside the API (the dashboard) shows an error: a page, not a problem document.
ErrorPage = Callable[[Request, int, str, Mapping[str, str]], Response]


def install(
    app: FastAPI,
    *,
    pages: tuple[str, ErrorPage] | None = None,
    disk_full: Callable[[Request], bool] = lambda request: False,
) -> None:
    """Problem documents for every error; under `pages`' path prefix (the dashboard) its
    renderer's page instead, with the same status and detail. `disk_full(request)`: whether a
    filesystem the server writes is full now (what /readyz checks)."""

    def answer(
        request: Request,
        status: int,
        detail: str,
        errors: Sequence[FieldError] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> Response:
        if pages is not None and request.url.path.startswith(pages[0]):
            return pages[1](request, status, detail, dict(headers or {}))
        return problem_response(request, status, detail, errors=errors, headers=headers)

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> Response:
        return answer(request, exc.status, exc.detail, exc.errors, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        # Starlette's own 404 (unknown route) and 405 (with its Allow header). JSON bodies are
        # read by service.json_body, which raises Problems of its own.
        detail = exc.detail if isinstance(exc.detail, str) and exc.detail != _title(exc.status_code) else None
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = _allowed_methods(request)
        return answer(
            request,
            exc.status_code,
            detail or _STATUS_DETAIL.get(exc.status_code, _title(exc.status_code)),
            headers=headers,
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        errors = [_from_pydantic(e) for e in exc.errors()]
        return answer(request, 422, f"invalid request: {_summary(errors)}", errors)

    @app.exception_handler(HarvestError)
    async def _harvest(request: Request, exc: HarvestError) -> Response:
        # A core error is the caller's only where the route said its input was being checked
        # (core_errors_at, which answers 4xx naming the field); one that reaches here came from
        # data the server holds, so it is the server's fault.
        log.error("core error outside any caller-input check on %s %s: %s", request.method, request.url.path, exc)
        return answer(request, 500, "internal error; it has been logged", None)

    @app.exception_handler(ClientDisconnect)
    async def _disconnect(request: Request, exc: ClientDisconnect) -> Response:
        # The client hung up while its body was being read (an upload cancelled, a timeout on
        # its side): nothing went wrong here, and there is nobody left to answer.
        log.info("client hung up during %s %s", request.method, request.url.path)
        return Response(status_code=CLIENT_CLOSED_REQUEST)

    # The storage failing (a database restart, a full disk) is answered here, below Starlette's
    # last-resort handler, which would answer and then re-raise: the server then logs
    # "Exception in ASGI application" and closes the connection under a client that did
    # nothing wrong. What is not storage trouble is still a logged 500, on a connection kept.
    async def _storage(request: Request, exc: Exception) -> Response:
        problem = unavailable(exc, disk_full(request))
        if problem is None:
            log.exception("unhandled error on %s %s", request.method, request.url.path)
            return answer(request, 500, "internal error; it has been logged")
        log.warning("%s %s: %d: %s", request.method, request.url.path, problem.status, _first_line(exc))
        return answer(request, problem.status, problem.detail, headers=problem.headers)

    app.add_exception_handler(SQLAlchemyError, _storage)
    app.add_exception_handler(OSError, _storage)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return answer(request, 500, "internal error; it has been logged")


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0]


def _allowed_methods(request: Request) -> str:
    """Every method some route offers for this path (Starlette names only the first route's).
    A path the OpenAPI document names literally is that operation's resource alone:
    /v1/evaluations/check also fits GET /v1/evaluations/{evaluation_id}, but GET there looks up
    an evaluation called "check" (a 404), so Allow names what the document gives that path."""
    allowed = []
    for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"):
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] is Match.FULL for route in request.app.router.routes):
            allowed.append(method)
    documented = request.app.openapi()["paths"].get(request.scope["path"])
    if documented is not None:
        allowed = [m for m in allowed if m.lower() in documented]
    return ", ".join(allowed)


def _from_pydantic(error: Mapping[str, Any], prefix: Sequence[str | int] = ()) -> FieldError:
    loc = [*prefix, *(p if isinstance(p, int) else str(p) for p in error.get("loc", ()))]
    msg = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
    return field_error(loc, msg, str(error.get("type", "value_error")))


# For the OpenAPI document: what every error response looks like.
_PROBLEM_REF = {"$ref": "#/components/schemas/ProblemDetail"}


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"description": _title(s), "content": {PROBLEM_JSON: {"schema": _PROBLEM_REF}}} for s in statuses}


def add_problem_schemas(doc: dict[str, Any]) -> None:
    """Register ProblemDetail (referenced by problem_responses) in the document's components."""
    schema = ProblemDetail.model_json_schema(ref_template="#/components/schemas/{model}")
    components = doc.setdefault("components", {}).setdefault("schemas", {})
    components.update(schema.pop("$defs", {}))
    components["ProblemDetail"] = schema
