"""The dashboard's policy history without a browser: tags set on the upload form (a bad one shown
and kept in the form), the policies page, one name's history over its versions (in version order,
on one scenario, with the strongest attack per ε), the links to it, and the per-episode CSV."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest

from harvest_core.policies.bundle import bundle_bytes
from harvest_core.policies.network import init_bundle
from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, bearer, scenario_json
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker


@pytest.fixture
def stack(settings: Settings) -> Iterator[tuple[TestClient, str, Worker]]:
    with TestClient(create_app(settings), base_url="http://testserver") as client:
        db = Database(settings.database_url)
        token = create_key(db, "alice")[1]
        assert client.post("/ui/signin", data={"api_key": token}, follow_redirects=False).status_code == 303
        worker = Worker(JobStore(db), WorkerSettings(database_url=settings.database_url, poll_seconds=0.05))
        yield client, token, worker
        db.dispose()


def _csrf(html: str) -> str:
    return re.search(r'name="csrf" value="([^"]+)"', html).group(1)  # type: ignore[union-attr]


def upload_version(client: TestClient, seed: int, version: str, name: str = "moving") -> str:
    data = bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=seed))
    form = {"csrf": _csrf(client.get("/ui/new").text), "name": name, "version": version}
    done = client.post(
        "/ui/policies", data=form, files={"file": (f"v{version}.safetensors", data)}, follow_redirects=False
    )
    assert done.status_code == 303, done.text
    return done.headers["location"].split("uploaded=")[1]


def evaluate(client: TestClient, token: str, worker: Worker, policy: str, **extra: object) -> str:
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "attacks": ["uniform"], "epsilons": [0.05, 0.1]}
    job = client.post("/v1/evaluations", json={**body, "episodes": 3, "seed": 1, **extra}, headers=bearer(token))
    assert job.status_code == 202, job.text
    assert worker.run_once()
    return job.json()["id"]


def test_history_over_versions(stack: tuple[TestClient, str, Worker]) -> None:
    client, token, worker = stack
    # uploaded out of order: the page orders them as numbered
    v10, v9, v2 = upload_version(client, 0, "1.10"), upload_version(client, 1, "1.9"), upload_version(client, 2, "2")
    jobs = {v: evaluate(client, token, worker, p) for v, p in (("1.10", v10), ("1.9", v9), ("2", v2))}
    scenario = client.post("/v1/scenarios", json=scenario_json(), headers=bearer(token)).json()["id"]
    newest = evaluate(client, token, worker, v2, scenario=scenario, epsilons=[0.05])  # another scenario (stored)
    page = client.get("/ui/history/moving")
    assert page.status_code == 200
    # the default scenario is the newest evaluation's: only v2 has one there
    assert f"selected>{scenario}" in page.text
    assert re.findall(r'href="/ui/evaluations/(ev_\w+)"', page.text) == [newest]
    on4 = client.get("/ui/history/moving", params={"scenario": "preset:paper-4-targets"}).text
    assert re.findall(r'data-version="([^"]+)"', on4) == ["1.9", "1.10", "2"]
    for version, job in jobs.items():
        assert f'/ui/evaluations/{job}"' in on4, version
    assert on4.count('<svg class="chart"') == 1  # ECT per version (no radius asked for)
    assert "uniform ε=0.1" in on4 and "nominal" in on4
    report = client.get(f"/v1/evaluations/{jobs['1.9']}", headers=bearer(token)).json()["result"]
    nominal = f"{report['conditions'][0]['ect']['mean']:.3f}"
    row = re.search(r'data-version="1.9">(.*?)</tr>', on4, re.S).group(1)  # type: ignore[union-attr]
    assert nominal in row and "uniform" in row
    # linked from the evaluation page and the policies page
    assert "/ui/history/moving?scenario=preset%3Apaper-4-targets" in client.get(f"/ui/evaluations/{jobs['2']}").text
    policies = client.get("/ui/policies").text
    assert policies.count('href="/ui/history/moving"') >= 3 and ">1.10<" in policies


def test_unknown_or_malformed_names_and_versions_without_evaluations(stack: tuple[TestClient, str, Worker]) -> None:
    client, _, _ = stack
    assert client.get("/ui/history/nobody").status_code == 404
    assert client.get("/ui/history/bad%20name").status_code == 422
    upload_version(client, 0, "1")
    empty = client.get("/ui/history/moving")
    assert empty.status_code == 200 and 'id="history-empty"' in empty.text


def test_a_bad_tag_on_the_form_is_shown_and_kept(stack: tuple[TestClient, str, Worker]) -> None:
    client, _, _ = stack
    data = bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=0))
    form = {"csrf": _csrf(client.get("/ui/new").text), "name": "bad name", "version": "1"}
    page = client.post("/ui/policies", data=form, files={"file": ("p.safetensors", data)})
    assert page.status_code == 422
    assert "body.name" in page.text and 'value="bad name"' in page.text
    form["name"] = "good"
    assert (
        client.post(
            "/ui/policies", data=form, files={"file": ("p.safetensors", data)}, follow_redirects=False
        ).status_code
        == 303
    )
    form["csrf"] = _csrf(client.get("/ui/new").text)
    other = bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=1))
    conflict = client.post("/ui/policies", data=form, files={"file": ("q.safetensors", other)})
    assert conflict.status_code == 409 and "new version" in conflict.text


def test_the_dashboards_csv_is_the_apis(stack: tuple[TestClient, str, Worker]) -> None:
    client, token, worker = stack
    job = evaluate(client, token, worker, upload_version(client, 0, "1"))
    page = client.get(f"/ui/evaluations/{job}").text
    assert f'href="/ui/evaluations/{job}/episodes.csv"' in page
    assert f"/ui/evaluations/{job}/episodes.csv?attack=uniform&amp;epsilon=0.1" in page
    api = client.get(f"/v1/evaluations/{job}/episodes.csv", headers=bearer(token)).text
    assert client.get(f"/ui/evaluations/{job}/episodes.csv").text == api
    one = client.get(f"/ui/evaluations/{job}/episodes.csv", params={"attack": "uniform", "epsilon": 0.1})
    assert one.text.count("\nuniform,0.1,") == 3 and "none" not in one.text
    assert f'filename="{job}-uniform-0.1-episodes.csv"' in one.headers["content-disposition"]
    missing = client.get(f"/ui/evaluations/{job}/episodes.csv", params={"attack": "pgd"})
    assert missing.status_code == 404 and "its conditions" in missing.text
    client.cookies.clear()
    assert client.get(f"/ui/evaluations/{job}/episodes.csv", follow_redirects=False).status_code == 303
