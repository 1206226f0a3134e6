"""How HarvestClient talks HTTP: one call retried on what a later attempt may get past
(connection errors, 429, 502/503/504, honouring Retry-After), a problem answer raised as its
typed ApiError, an answer parsed into the wire's model, an id quoted as one path segment, and a
cursor-paged listing walked item by item.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, TypeVar
from urllib.parse import quote

from pydantic import BaseModel

from harvest_client.errors import TransportError, raise_for_problem
from harvest_wire.schemas import Page

if TYPE_CHECKING:
    import httpx

M = TypeVar("M", bound=BaseModel)

RETRY_STATUSES = frozenset({429, 502, 503, 504})


def new_http_client(base_url: str, timeout: float) -> httpx.Client:
    """The client's own HTTP connection pool. httpx is imported here, when a client is made,
    not with the package: it is half of `import harvest_client`'s time (it loads its command
    line's dependencies too), which a script that only reads the errors or the wire models
    should not pay."""
    import httpx

    return httpx.Client(base_url=base_url, timeout=timeout)


def send(
    http: httpx.Client,
    method: str,
    path: str,
    *,
    headers: dict[str, str],
    retry: bool,
    retries: int,
    backoff: float,
    sleep: Callable[[float], None],
    **kwargs: Any,
) -> httpx.Response:
    """`method path` through `http`; when `retry`, up to `retries` further attempts on a
    connection error or a RETRY_STATUSES answer, waiting Retry-After (else `backoff` seconds,
    doubling). The answer, or its problem raised as an ApiError; TransportError when the
    server cannot be reached."""
    import httpx  # loaded by new_http_client or by whoever made `http`

    attempt = 0
    while True:
        try:
            response = http.request(method, path, headers=headers, **kwargs)
        except httpx.TransportError as exc:
            if not retry or attempt >= retries:
                raise TransportError(f"{method} {path}: {type(exc).__name__}: {exc}") from exc
            sleep(backoff * 2**attempt)
        else:
            if not (retry and response.status_code in RETRY_STATUSES and attempt < retries):
                raise_for_problem(response)
                return response
            sleep(retry_after(response, backoff * 2**attempt))
        attempt += 1


def retry_after(response: httpx.Response, default: float) -> float:
    """Seconds to wait from a Retry-After header (delta-seconds; the HTTP-date form and
    anything unreadable fall back to `default`)."""
    value = response.headers.get("Retry-After", "").strip()
    try:
        seconds = float(value)
    except ValueError:
        return default
    return seconds if 0 <= seconds < 3600 else default


def path_segment(value: str) -> str:
    """An id as one path segment, quoted, so that "../x" cannot address another route."""
    return quote(value, safe="")


def parse_answer(model: type[M], response: httpx.Response) -> M:
    """The answer as `model`; TransportError for an answer that does not validate."""
    try:
        return model.model_validate_json(response.content)
    except ValueError as exc:
        raise TransportError(
            f"{response.request.method} {response.request.url.path}: unexpected answer: {exc}"
        ) from None


def iter_pages(fetch: Callable[[str | None], Page[Any]]) -> Iterator[Any]:
    """Every item of a cursor-paged listing, `fetch(cursor)` giving one page."""
    cursor: str | None = None
    while True:
        page = fetch(cursor)
        yield from page.items
        if page.next_cursor is None:
            return
        cursor = page.next_cursor
