"""/metrics (issue 12, defect 8 and the metrics it asks for): prometheus_client's exposition,
behind its own token, with process, build, request, job, gate, attempt and reclaim metrics."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer, make_settings
from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus

METRICS_TOKEN = "m" * 32


@pytest.fixture
def metrics_client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(tmp_path, metrics_token=METRICS_TOKEN))) as client:
        yield client


def _samples(client: TestClient) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    response = client.get("/metrics", headers=bearer(METRICS_TOKEN))
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(response.text)
        for s in family.samples
    }


def test_metrics_need_their_token(metrics_client: TestClient, token: str) -> None:
    assert_problem(metrics_client.get("/metrics"), 401)
    assert_problem(metrics_client.get("/metrics", headers=bearer("x" * 32)), 401)
    assert_problem(metrics_client.get("/metrics", headers=bearer(token)), 401)  # an API key is not the metrics token


def test_metrics_are_off_without_a_token(client: TestClient) -> None:
    assert (
        "HARVEST_METRICS_TOKEN" in assert_problem(client.get("/metrics", headers=bearer(METRICS_TOKEN)), 404)["detail"]
    )


def test_what_the_metrics_show(metrics_client: TestClient) -> None:
    store = metrics_client.app.state.services.store
    passed, _ = store.enqueue(owner="key_a", payload=make_payload(1))
    failed, _ = store.enqueue(owner="key_a", payload=make_payload(2))
    lost, _ = store.enqueue(owner="key_a", payload=make_payload(3))
    for job, gate in ((passed, {"passed": True, "checks": []}), (failed, {"passed": False, "checks": []})):
        claim = store.claim("w1", 30)
        assert claim.job.id == job.id
        store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result={"gate": gate})
    store.claim("w-dead", 30)
    assert store.release_dead_worker("w-dead", "its process exited with -9") == 1
    metrics_client.get("/readyz")
    samples = _samples(metrics_client)
    assert samples[("harvest_jobs", (("status", "queued"),))] == 1
    assert samples[("harvest_jobs", (("status", "succeeded"),))] == 2
    assert samples[("harvest_job_duration_seconds_count", (("status", "succeeded"),))] == 2
    verdicts = {v: samples[("harvest_gate_verdicts_total", (("verdict", v),))] for v in ("passed", "failed", "none")}
    assert verdicts == {"passed": 1, "failed": 1, "none": 0}
    assert samples[("harvest_job_attempts_total", ())] == 3
    assert samples[("harvest_job_reclaims_total", ())] == 1
    assert (
        samples[
            (
                "harvest_http_request_duration_seconds_count",
                (("method", "GET"), ("route", "/readyz"), ("status", "200")),
            )
        ]
        == 1
    )
    assert ("harvest_workers_live", ()) in samples
    assert any(name == "harvest_build_info" for name, _ in samples)
    assert ("process_cpu_seconds_total", ()) in samples  # process metrics (Linux)
    assert store.get("key_a", lost.id).status is JobStatus.QUEUED


def _request_series(client: TestClient) -> set[tuple[tuple[str, str], ...]]:
    return {
        labels
        for name, labels in _samples(client)
        if name == "harvest_http_request_duration_seconds_count" and ("route", "/metrics") not in labels
    }


def test_unknown_methods_and_paths_add_no_series(metrics_client: TestClient) -> None:
    """Issue 28, D3: label values come from fixed sets, whatever the requests say."""
    for n in range(20):
        metrics_client.request(f"FOO{n}", "/v1/policies")
        metrics_client.request(f"BAR{n}", f"/nowhere/{n}")
        metrics_client.get(f"/nowhere/{n}")
    series = _request_series(metrics_client)
    assert {dict(labels)["method"] for labels in series} == {"other", "GET"}
    assert {dict(labels)["route"] for labels in series} <= {"/v1/policies", "unmatched"}
    assert len(series) <= 4, series
