"""Policy tags: a name and a version at upload, validated (422 naming the field), one file per
version of a name (the same file again is the row already there, another a 409), shown with the
policy and listed by name; on SQLite and PostgreSQL (the unique constraint and the filter are SQL)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from harvest_core.policies.bundle import bundle_bytes
from harvest_core.policies.network import init_bundle
from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer


@pytest.fixture
def tagged(each_db_settings: Settings) -> Iterator[tuple[TestClient, str, str]]:
    with TestClient(create_app(each_db_settings)) as client:
        db = Database(each_db_settings.database_url)
        alice, bob = create_key(db, "alice")[1], create_key(db, "bob")[1]
        yield client, alice, bob
        db.dispose()


def _bundle(seed: int) -> bytes:
    return bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=seed))


def _upload(client: TestClient, token: str, data: bytes, **fields: str) -> Any:
    files = {"file": ("p.safetensors", data, "application/octet-stream")}
    return client.post("/v1/policies", files=files, data=fields, headers=bearer(token))


def test_tags_are_stored_shown_and_listed_by_name(tagged: tuple[TestClient, str, str]) -> None:
    client, alice, bob = tagged
    v1 = _upload(client, alice, _bundle(0), name="ppo-smooth", version="1")
    assert v1.status_code == 201, v1.text
    assert (v1.json()["name"], v1.json()["version"]) == ("ppo-smooth", "1")
    v2 = _upload(client, alice, _bundle(1), name="ppo-smooth", version="2").json()
    other = _upload(client, alice, _bundle(2), name="ddqn", version="1").json()
    untagged = _upload(client, alice, _bundle(3)).json()
    assert (untagged["name"], untagged["version"]) == (None, None)
    assert client.get(f"/v1/policies/{v2['id']}", headers=bearer(alice)).json() == v2

    def listed(token: str, **query: str) -> list[str]:
        response = client.get("/v1/policies", params=query, headers=bearer(token))
        assert response.status_code == 200, response.text
        return [p["id"] for p in response.json()["items"]]

    assert listed(alice, name="ppo-smooth") == [v2["id"], v1.json()["id"]]  # newest first
    assert listed(alice, name="ppo-smooth", version="1") == [v1.json()["id"]]
    assert listed(alice, name="ddqn") == [other["id"]]
    assert listed(alice) == [untagged["id"], other["id"], v2["id"], v1.json()["id"]]
    assert listed(bob, name="ppo-smooth") == []  # another key's tags are its own
    # bob may use the same name and version: tags are per key
    assert _upload(client, bob, _bundle(0), name="ppo-smooth", version="1").status_code == 201


def test_one_file_per_version(tagged: tuple[TestClient, str, str]) -> None:
    client, alice, _ = tagged
    first = _upload(client, alice, _bundle(0), name="ppo", version="1.0")
    assert first.status_code == 201
    again = _upload(client, alice, _bundle(0), name="ppo", version="1.0")
    assert again.status_code == 200 and again.json() == first.json()  # the same file: the row already there
    conflict = assert_problem(_upload(client, alice, _bundle(1), name="ppo", version="1.0"), 409)
    assert first.json()["id"] in conflict["detail"] and "new version" in conflict["detail"]
    # untagged uploads of one file never collide: NULL tags are distinct
    assert _upload(client, alice, _bundle(0)).status_code == 201
    assert _upload(client, alice, _bundle(0)).status_code == 201
    # a name without a version is a tag too, once per file
    assert _upload(client, alice, _bundle(2), name="ppo").status_code == 201
    assert_problem(_upload(client, alice, _bundle(3), name="ppo"), 409)


@pytest.mark.parametrize(
    ("fields", "field", "words"),
    [
        ({"name": "a b"}, "body.name", "letters, digits"),
        ({"name": "-lead"}, "body.name", "start with a letter or digit"),
        ({"name": "x" * 101}, "body.name", "at most 100"),
        ({"name": ""}, "body.name", "empty"),
        ({"name": "ok", "version": "1/2"}, "body.version", "letters, digits"),
        ({"name": "ok", "version": "v" * 65}, "body.version", "at most 64"),
        ({"version": "1"}, "body.name", "a version needs a name"),
        ({"name": "ok\u00e9"}, "body.name", "letters, digits"),
    ],
)
def test_bad_tags_are_422_naming_the_field(
    tagged: tuple[TestClient, str, str], fields: dict[str, str], field: str, words: str
) -> None:
    client, alice, _ = tagged
    body = assert_problem(_upload(client, alice, _bundle(0), **fields), 422)
    assert [e["field"] for e in body["errors"]] == [field]
    assert words in body["errors"][0]["msg"]
    assert client.get("/v1/policies", headers=bearer(alice)).json()["items"] == []  # nothing stored


@pytest.mark.parametrize(
    ("query", "field"),
    [({"name": "a b"}, "query.name"), ({"version": "1"}, "query.name"), ({"name": "x" * 101}, "query.name")],
)
def test_bad_list_filters_are_422(tagged: tuple[TestClient, str, str], query: dict[str, str], field: str) -> None:
    client, alice, _ = tagged
    body = assert_problem(client.get("/v1/policies", params=query, headers=bearer(alice)), 422)
    assert field in [e["field"] for e in body["errors"]]
