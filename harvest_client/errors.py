"""Errors the client raises: every problem+json answer becomes an ApiError subclass chosen by
its status, carrying the document's detail and, for a 422, each offending field's path."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from harvest_wire.problems import FieldError, ProblemDetail

if TYPE_CHECKING:  # a response or headers reach these only from a client, which imported httpx
    import httpx


class HarvestClientError(Exception):
    """Anything the client raises."""


class TransportError(HarvestClientError):
    """The server could not be reached (after the retries), or answered with something that
    is not the API's (a proxy's HTML page, a truncated body)."""


class WaitTimeout(HarvestClientError):
    """wait() gave up before the job reached a terminal status; the job goes on."""

    def __init__(self, evaluation_id: str, status: str, seconds: float) -> None:
        super().__init__(f"evaluation {evaluation_id} still {status} after {seconds:g} s")
        self.evaluation_id = evaluation_id
        self.status = status


class ApiError(HarvestClientError):
    """A problem+json answer (RFC 9457)."""

    def __init__(self, problem: ProblemDetail, headers: httpx.Headers | None = None) -> None:
        super().__init__(f"{problem.status} {problem.title}: {problem.detail}")
        self.problem = problem
        self.status = problem.status
        self.detail = problem.detail
        if headers is None:
            import httpx

            headers = httpx.Headers()
        self.headers = headers

    @property
    def errors(self) -> list[FieldError]:
        return self.problem.errors or []

    @property
    def fields(self) -> list[str]:
        """The offending fields' paths, e.g. ['body.episodes', 'body.epsilons[1]']."""
        return [e.field for e in self.errors]


class BadRequest(ApiError):
    """400: a malformed request (e.g. multipart)."""


class Unauthorized(ApiError):
    """401: no token, or an invalid or revoked one."""


class NotFound(ApiError):
    """404: no such resource for this token (another token's look the same)."""


class Conflict(ApiError):
    """409: the resource is not in a state for this (cancel a finished job, JUnit too early)."""


class PayloadTooLarge(ApiError):
    """413: over the server's body or upload limit."""


class UnsupportedMediaType(ApiError):
    """415."""


class InvalidRequest(ApiError):
    """422: the request names a bad field; `fields` and `errors` say which."""


class ServerError(ApiError):
    """5xx: the server's fault (503 carries a Retry-After)."""


_BY_STATUS: dict[int, type[ApiError]] = {
    400: BadRequest,
    401: Unauthorized,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: InvalidRequest,
}


def raise_for_problem(response: httpx.Response) -> None:
    """Raise the typed error of a 4xx/5xx answer; nothing for a success."""
    if response.status_code < 400:
        return
    problem = _problem(response)
    cls = _BY_STATUS.get(response.status_code, ServerError if response.status_code >= 500 else ApiError)
    raise cls(problem, response.headers)


def _problem(response: httpx.Response) -> ProblemDetail:
    body: Any = None
    try:
        body = response.json()
        return ProblemDetail.model_validate(body)
    except (ValueError, ValidationError):
        # Not the API's problem document (a proxy in between?): keep what a person needs.
        text = response.text.strip().splitlines()
        detail = text[0][:300] if text else "(empty body)"
        return ProblemDetail(title=response.reason_phrase or "Error", status=response.status_code, detail=detail)
