"""Errors are RFC 9457 problem documents, whatever produced them; limits give clear 4xx."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from harvest_store.db import Database
from service.auth import create_key
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer, make_settings, upload


def test_unknown_route_and_method(client: Any) -> None:
    assert assert_problem(client.get("/nowhere"), 404)["instance"] == "/nowhere"
    assert_problem(client.get("/v1/nothing/here"), 404)
    response = client.delete("/v1/evaluations")
    assert_problem(response, 405)
    assert set(response.headers["allow"].replace(" ", "").split(",")) == {"GET", "POST"}


def test_allow_names_what_the_literal_route_offers(client: Any) -> None:
    """/v1/evaluations/check also fits GET /v1/evaluations/{evaluation_id}; the document (and so
    Allow) gives that path POST alone (schemathesis ST205)."""
    response = client.request("OPTIONS", "/v1/evaluations/check")
    assert_problem(response, 405)
    assert response.headers["allow"] == "POST"
    # a parametrised path keeps every method of its routes
    assert (
        assert_problem(client.request("PUT", "/v1/evaluations/ev_1"), 405)
        and client.request("PUT", "/v1/evaluations/ev_1").headers["allow"] == "GET"
    )


def test_malformed_json(client: Any, token: str) -> None:
    response = client.post(
        "/v1/scenarios", content=b'{"name": ', headers=bearer(token) | {"Content-Type": "application/json"}
    )
    body = assert_problem(response, 422)
    assert body["errors"][0]["type"] == "json_invalid"
    assert_problem(
        client.post("/v1/scenarios", content=b"[1, 2]", headers=bearer(token) | {"Content-Type": "application/json"}),
        422,
    )
    assert_problem(
        client.post("/v1/evaluations", content=b"", headers=bearer(token) | {"Content-Type": "application/json"}), 422
    )


@pytest.fixture
def small_limits(tmp_path: Path) -> Iterator[tuple[TestClient, str]]:
    settings = make_settings(tmp_path, max_upload_bytes=20_000, max_json_bytes=2_000)
    with TestClient(create_app(settings)) as client:
        yield client, create_key(Database(settings.database_url), "x")[1]


def test_oversized_upload_is_413(small_limits: tuple[TestClient, str], tmp_path: Path, policy_bytes: bytes) -> None:
    client, token = small_limits
    assert len(policy_bytes) > 20_000
    body = assert_problem(upload(client, token, policy_bytes), 413)
    assert "20000" in body["detail"]
    # Far over the limit: refused on its Content-Length, before the body is read.
    assert_problem(upload(client, token, os.urandom(200_000)), 413)
    assert not (tmp_path / "data" / "policies").exists()


def test_oversized_json_is_413_with_or_without_content_length(small_limits: tuple[TestClient, str]) -> None:
    client, token = small_limits
    big = b'{"name": "' + b"x" * 5_000 + b'"}'
    headers = bearer(token) | {"Content-Type": "application/json"}
    assert_problem(client.post("/v1/scenarios", content=big, headers=headers), 413)

    def chunks() -> Iterator[bytes]:  # chunked transfer: no Content-Length to check up front
        for i in range(0, len(big), 500):
            yield big[i : i + 500]

    assert_problem(client.post("/v1/scenarios", content=chunks(), headers=headers), 413)


def test_an_unexpected_error_is_a_problem_too(client: Any, token: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.routes import presets

    def boom(name: str) -> None:
        raise RuntimeError("bug")

    monkeypatch.setattr(presets, "_public", boom)
    raising = TestClient(client.app, raise_server_exceptions=False)
    body = assert_problem(raising.get("/v1/presets", headers=bearer(token)), 500)
    assert "bug" not in body["detail"]  # internals stay in the log


TOO_DEEP = "invalid request: body: JSON nested too deeply to be read (a harvest request needs a few levels at most)"
# What each route answers when the parser did read the nesting: the route's own refusal.
READ_BUT_REFUSED = {
    "/v1/scenarios": (
        "invalid request: body.targets: Field required; body.agents: Field required; "
        "body.height: Field required (and 6 more)"
    ),
    "/v1/evaluations": "invalid request: body.gate: nested more than 16 levels deep",
}


@pytest.mark.parametrize("depth", [950, 954, 958, 1_000, 100_000])
@pytest.mark.parametrize("path", ["/v1/scenarios", "/v1/evaluations"])
def test_deeply_nested_json_is_a_422_never_a_500(client: Any, token: str, path: str, depth: int) -> None:
    # Around Python's recursion limit (1000) the parser reads it or gives up, depending on how
    # deep the stack already is; at and beyond the limit it always gives up. Either way: a 422
    # that says what is wrong.
    nested = "[" * depth + "]" * depth
    raw = (
        f'{{"scenario": "preset:paper-4-targets", "policy": "po_000000000000000000000000", "gate": {{"x": {nested}}}}}'
    )
    raising = TestClient(client.app, raise_server_exceptions=False)
    response = raising.post(path, content=raw, headers=bearer(token) | {"Content-Type": "application/json"})
    body = assert_problem(response, 422)
    if depth >= 1_000 or body["errors"][0]["type"] == "json_too_deep":
        assert body["detail"] == TOO_DEEP
        assert body["errors"] == [
            {
                "loc": ["body"],
                "field": "body",
                "msg": TOO_DEEP.removeprefix("invalid request: body: "),
                "type": "json_too_deep",
            }
        ]
    else:
        assert body["detail"] == READ_BUT_REFUSED[path]


def test_nesting_in_free_form_objects_is_bounded(client: Any, token: str) -> None:
    raw = (
        '{"scenario": "preset:paper-4-targets", "policy": "po_000000000000000000000000", "gate": {"x": '
        + "[" * 20
        + "]" * 20
        + "}}"
    )
    body = assert_problem(
        client.post("/v1/evaluations", content=raw, headers=bearer(token) | {"Content-Type": "application/json"}), 422
    )
    assert body["errors"][0]["field"] == "body.gate" and "nested more than 16 levels" in body["detail"]


def test_too_deep_to_parse_and_not_utf8(client: Any, token: str) -> None:
    headers = bearer(token) | {"Content-Type": "application/json"}
    body = assert_problem(client.post("/v1/evaluations", content=b"[" * 100_000, headers=headers), 422)
    assert body["errors"] == [
        {
            "loc": ["body"],
            "field": "body",
            "msg": body["detail"].removeprefix("invalid request: body: "),
            "type": "json_too_deep",
        }
    ]
    assert "nested too deeply" in body["detail"]
    body = assert_problem(client.post("/v1/evaluations", content=b'{"scenario": "\xff\xfe"}', headers=headers), 422)
    assert "UTF-8" in body["detail"]
