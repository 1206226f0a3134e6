"""The dashboard without a browser: sign-in and its cookie, CSRF, per-owner isolation, and
every page rendering its charts from a real report (jobs run in process)."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest

from harvest_store.db import Database
from service.auth import create_key, revoke_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker


@pytest.fixture
def app_stack(settings: Settings) -> Iterator[tuple[TestClient, Database, Worker]]:
    with TestClient(create_app(settings), base_url="http://testserver") as client:
        db = Database(settings.database_url)
        ws = WorkerSettings(
            database_url=settings.database_url, data_dir=settings.data_dir, lease_seconds=5, poll_seconds=0.05
        )
        yield client, db, Worker(JobStore(db), ws)
        db.dispose()


def _csrf(html: str) -> str:
    return re.search(r'name="csrf" value="([^"]+)"', html).group(1)  # type: ignore[union-attr]


def _sign_in(client: TestClient, token: str) -> None:
    response = client.post("/ui/signin", data={"api_key": token, "next": "/ui/new"}, follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == "/ui/new"
    cookie = response.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "path=/ui" in cookie
    assert token.lower() not in cookie  # the token never goes to the browser


def _start(client: TestClient, worker: Worker, policy_bytes: bytes, gate_max_ect: str) -> str:
    page = client.get("/ui/new").text
    uploaded = client.post(
        "/ui/policies",
        data={"csrf": _csrf(page)},
        files={"file": ("plain.safetensors", policy_bytes)},
        follow_redirects=False,
    )
    assert uploaded.status_code == 303, uploaded.text
    page = client.get(uploaded.headers["location"]).text
    policy = re.search(r"Uploaded policy <code>(po_\w+)</code>", page).group(1)  # type: ignore[union-attr]
    form = {
        "csrf": _csrf(page),
        "policy": policy,
        "scenario": "preset:paper-4-targets",
        "attacks": ["uniform"],
        "epsilons": "0.025 0.05",
        "episodes": "2",
        "seed": "1",
        "gate": "on",
        "max_degradation": "10",
        "min_completion_rate": "0",
        "max_ect": gate_max_ect,
        "use_ci_bound": "on",
        "idempotency_key": f"k-{gate_max_ect}",
    }
    started = client.post("/ui/evaluations", data=form, follow_redirects=False)
    assert started.status_code == 303, started.text
    assert worker.run_once()
    return started.headers["location"].rsplit("/", 1)[1]


def test_dashboard_end_to_end(app_stack: tuple[TestClient, Database, Worker], policy_bytes: bytes) -> None:
    client, db, worker = app_stack
    assert client.get("/ui/evaluations", follow_redirects=False).headers["location"].startswith("/ui/signin")
    assert client.post("/ui/signin", data={"api_key": "hvst_wrong"}).status_code == 401
    alice = create_key(db, "alice")[1]
    # Login CSRF: another site cannot sign this browser in with the attacker's key.
    assert (
        client.post("/ui/signin", data={"api_key": alice}, headers={"Origin": "https://evil.example"}).status_code
        == 403
    )
    _sign_in(client, alice)
    passed, failed = _start(client, worker, policy_bytes, "1000"), _start(client, worker, policy_bytes, "0.001")

    listing = client.get("/ui/evaluations").text
    assert listing.count("verdict-passed") == 1 and listing.count("verdict-failed") == 1 and passed in listing
    page = client.get(f"/ui/evaluations/{failed}").text
    policy = re.search(r"<code>(po_\w+)</code> \(sha256", page).group(1)  # type: ignore[union-attr]
    # Named as a person names them: the uploaded file and the scenario's name, not ids.
    assert re.search(r"<h1>[^<]*\.safetensors on paper-4-targets", page), page[:2000]
    # "How robust?" first: one headline row per epsilon, the strongest attack at each.
    headline = page.split('id="headline"')[1].split("</table>")[0]
    assert headline.count("<tr>") == 1 + 2 and page.index('id="headline"') < page.index('id="gate-checks"')
    # The gate as a table, failures first, and what it checked.
    checks = page.split('id="gate-checks"')[1].split("</table>")[0]
    assert checks.index("FAIL") < checks.index("pass") and "Checked: max_degradation 10, min_completion_rate 0" in page
    filtered = client.get(f"/ui/evaluations?policy={policy}").text  # each run uploaded its own row
    assert failed in filtered and passed not in filtered
    for section in ("chart-ect", "chart-completion", "chart-map", "chart-targets", "gate-checks"):
        assert f'id="{section}"' in page
    assert page.count('class="band"') == 1 and page.count('class="range"') == 4 and page.count('class="bar"') == 8
    assert page.count('class="path"') == 6  # 3 agents, nominal and attacked
    assert client.get(f"/ui/evaluations/{failed}/junit.xml").content.startswith(b"<?xml")
    assert client.get(f"/ui/evaluations/{failed}/report.json").json()["gate"]["passed"] is False
    compare = client.get(f"/ui/compare?a={passed}&b={failed}").text
    assert 'id="chart-ect"' in compare and compare.count('class="band"') == 2
    # Three side by side (plain, smooth, robust: issue 22): a column of each per condition.
    three = client.get(f"/ui/compare?a={passed}&b={failed}&c={passed}").text
    assert three.count('class="band"') == 3 and three.count(" completion</th>") == 3
    assert client.get(f"/ui/compare?a={passed}&b={failed}&c=ev_nope").status_code == 404

    # A bad form is shown again with the API's field errors; nothing is queued.
    page = client.get("/ui/new").text
    bad = client.post(
        "/ui/evaluations",
        data={"csrf": _csrf(page), "policy": "po_nope", "scenario": "preset:paper-4-targets", "episodes": "0"},
    )
    assert bad.status_code == 422 and "body.episodes" in bad.text

    # CSRF: a POST without the token, or from another origin, is refused.
    assert client.post(f"/ui/evaluations/{passed}/cancel", data={}).status_code == 403
    assert (
        client.post(
            f"/ui/evaluations/{passed}/cancel", data={"csrf": _csrf(page)}, headers={"Origin": "http://evil.example"}
        ).status_code
        == 403
    )

    # Isolation: another key sees none of it; a revoked key's session ends at once.
    bob = create_key(db, "bob")
    client.cookies.clear()
    _sign_in(client, bob[1])
    assert passed not in client.get("/ui/evaluations").text
    for path in (
        f"/ui/evaluations/{passed}",
        f"/ui/evaluations/{passed}/report.json",
        f"/ui/compare?a={passed}&b={failed}",
    ):
        assert client.get(path).status_code == 404, path
    revoke_key(db, bob[0].id)
    assert client.get("/ui/evaluations", follow_redirects=False).status_code == 303


def test_sign_in_redirects_only_to_the_dashboard(app_stack: tuple[TestClient, Database, Worker]) -> None:
    client, db, _ = app_stack
    token = create_key(db, "alice")[1]
    for target in ("https://evil.example/", "//evil.example", "/ui//evil.example", "/v1/policies"):
        response = client.post("/ui/signin", data={"api_key": token, "next": target}, follow_redirects=False)
        assert response.headers["location"] == "/ui/evaluations", target


def test_the_form_asks_for_reference_radius_and_settings_and_keeps_them_after_an_error(
    app_stack: tuple[TestClient, Database, Worker],
) -> None:
    client, db, _ = app_stack
    _sign_in(client, create_key(db, "alice")[1])
    page = client.get("/ui/new").text
    for field in ("reference", "radius_attack", "attack_settings", "max_optimality_gap", "max_certified_action_shift"):
        assert f'id="{field}"' in page, field
    form = {
        "csrf": _csrf(page),
        "policy": "po_nope",
        "scenario": "preset:paper-4-targets",
        "attacks": ["pgd", "uniform"],
        "epsilons": "0.05",
        "attack_settings": '{"pgd": {"stepz": 3}}',
        "reference": "on",
        "radius_attack": "pgd",
        "gate": "on",
        "max_degradation": "0.2",
    }
    bad = client.post("/ui/evaluations", data=form)
    # The typo is named with the fields it could have been, and every choice is still there.
    assert bad.status_code == 422 and "stepz" in bad.text and "known fields: steps" in bad.text
    for attack in ("pgd", "uniform"):
        assert re.search(rf'id="attack-{attack}" checked', bad.text), attack
    assert 'id="reference" checked' in bad.text and '<option value="pgd" selected>' in bad.text
    assert "{&#34;pgd&#34;: {&#34;stepz&#34;: 3}}" in bad.text or '{"pgd": {"stepz": 3}}' in bad.text


def test_evaluation_page_shows_both_gaps_of_the_reference(
    app_stack: tuple[TestClient, Database, Worker], policy_bytes: bytes, monkeypatch
) -> None:
    from harvest_core.planning.gap import BestKnown
    from tests.service.api_helpers import bearer, upload

    monkeypatch.setattr(
        "harvest_core.planning.gap.plan_reference", lambda scenario, **_: BestKnown(13.5, "fake planner", 12.5)
    )
    client, db, worker = app_stack
    key = create_key(db, "carol")[1]
    policy = upload(client, key, policy_bytes).json()["id"]
    body = {"scenario": "preset:paper-4-targets", "policy": policy, "episodes": 1, "reference": True}
    job = client.post("/v1/evaluations", json=body, headers=bearer(key)).json()["id"]
    assert worker.run_once()
    _sign_in(client, key)
    page = client.get(f"/ui/evaluations/{job}").text
    reference = client.get(f"/ui/evaluations/{job}/report.json").json()["reference"]
    assert 'id="reference"' in page and "fake planner" in page
    assert f"proved lower bound {reference['proved_lower_bound']:.3f}" in page
    assert f"proved gap at most {100 * reference['proved_optimality_gap']:+.2f} %" in page
    assert f"gap at most {100 * reference['lower_bound_gap']:+.2f} %" in page
