"""JSON request bodies as the API defines them (RFC 8259), read once, before FastAPI does.

FastAPI's own reading answers a body it cannot use in ways a client cannot act on: JSON sent
as text/plain or without a Content-Type reaches validation as bytes (a 422 about a "valid
dictionary"); json.loads(bytes) guesses UTF-16 and UTF-32, which the API does not speak; and
an integer of more digits than Python converts (4300) is a bare 400 "error parsing the body".
`JSONRoute` (the route class of every router) reads the body itself: 415 for another media type
or charset, 422 for what is not UTF-8 JSON, and integers too long for any field become floats
(inf beyond float range), so validation refuses them naming their field. Starlette caches the
parsed value in `request._json`, where FastAPI's `await request.json()` then finds it.
"""

from __future__ import annotations

import email.message
import json
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi.routing import APIRoute
from starlette.requests import Request
from starlette.responses import Response

from service.errors import Problem, field_error

# No field takes an integer of more digits than this (a seed < 2**63 has 19); longer ones are
# read as floats, so validation names the field instead of the parser failing as a whole.
MAX_INT_DIGITS = 40

_BOMS = (b"\xef\xbb\xbf", b"\xff\xfe", b"\xfe\xff")


def _int(text: str) -> int | float:
    digits = len(text) - text.startswith("-")
    return int(text) if digits <= MAX_INT_DIGITS else float(text)


def _unreadable(msg: str, type_: str) -> Problem:
    return Problem(422, f"invalid request: body: {msg}", errors=[field_error(["body"], msg, type_)])


def _check_media_type(value: str | None) -> None:
    if not value:
        raise Problem(415, "a JSON body needs Content-Type: application/json")
    message = email.message.Message()
    message["content-type"] = value
    subtype = message.get_content_subtype()
    if message.get_content_maintype() != "application" or not (subtype == "json" or subtype.endswith("+json")):
        raise Problem(415, f"this operation takes application/json, not {message.get_content_type()}")
    charset = message.get_param("charset")
    if isinstance(charset, str) and charset.lower() not in ("utf-8", "utf8"):
        raise Problem(415, f"JSON must be UTF-8 (RFC 8259), not charset={charset}")


def parse_json(body: bytes) -> Any:
    """The body as JSON, strictly: UTF-8 without a byte order mark, no NaN or Infinity."""
    if body.startswith(_BOMS) or b"\x00" in body[:4]:
        raise _unreadable("not UTF-8 encoded JSON (RFC 8259): a byte order mark, or UTF-16/32", "json_invalid")
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise _unreadable("not UTF-8 encoded JSON", "json_invalid") from None
    try:
        return json.loads(text, parse_int=_int, parse_constant=_no_constant, object_pairs_hook=_no_duplicate_keys)
    except json.JSONDecodeError as exc:
        msg = f"JSON decode error: {exc.msg} at line {exc.lineno} column {exc.colno}"
        raise Problem(
            422, f"invalid request: body: {msg}", errors=[field_error(["body", exc.pos], msg, "json_invalid")]
        ) from None
    except RecursionError:
        raise _unreadable(
            "JSON nested too deeply to be read (a harvest request needs a few levels at most)", "json_too_deep"
        ) from None
    except ValueError as exc:  # NaN / Infinity (_no_constant), a repeated key (_no_duplicate_keys)
        raise _unreadable(str(exc), "json_invalid") from None


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    # RFC 8259 leaves a repeated name's meaning open: parsers differ (first wins, last wins), so
    # a proxy and this server could read one body two ways. Refused, naming the key.
    found: dict[str, Any] = {}
    for key, value in pairs:
        if key in found:
            raise ValueError(f"the key {key!r} appears twice in one object")
        found[key] = value
    return found


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (numbers must be finite)")


class JSONRoute(APIRoute):
    """An APIRoute whose JSON body, if it takes one, is read by `parse_json`."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        if self.body_field is None:
            return handler

        async def strict_json_handler(request: Request) -> Response:
            body = await request.body()
            if body:  # an empty body is FastAPI's "Field required", which says it well
                _check_media_type(request.headers.get("content-type"))
                request._json = parse_json(body)  # Starlette's cache, read by request.json()
            return await handler(request)

        return strict_json_handler
