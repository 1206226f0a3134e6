"""A lattice policy over HTTP and in the dashboard: an ONNX upload converted by the CLI's own
converter (the same bundle, byte for byte), evaluated under pgd by a worker into the report
the library writes (argmax flips, certified argmax margin), bad uploads refused as 422s
naming the field; the dashboard uploads an .onnx and shows the margin and the flips."""

from __future__ import annotations

import io
import re
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import init_network
from harvest_core.policies.onnx_import import onnx_bundle
from harvest_core.sim.scenario import PRESETS
from harvest_store.db import Database
from service.auth import create_key
from service.config import Settings
from service.main import create_app
from tests.service.api_helpers import TestClient, assert_problem, bearer
from workers.config import WorkerSettings
from workers.store import JobStore
from workers.worker import Worker


@pytest.fixture
def stack(settings: Settings) -> Iterator[tuple[TestClient, str, Worker, Database]]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # as every worker process: the same bits as the library in process
    with TestClient(create_app(settings), base_url="http://testserver") as client:
        db = Database(settings.database_url)
        ws = WorkerSettings(
            database_url=settings.database_url, data_dir=settings.data_dir, lease_seconds=5, poll_seconds=0.05
        )
        yield client, create_key(db, "lattice")[1], Worker(JobStore(db), ws), db
        db.dispose()
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def lattice_onnx() -> bytes:
    net = init_network(PRESETS["paper-4-targets"], hidden=(16,), activation="relu", action_head="lattice", seed=4)
    with torch.no_grad():
        net.actor[-1].weight.mul_(300.0)
    net = net.float().eval()

    class Mean(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.net.mean_output(x)

    buf = io.BytesIO()
    torch.onnx.export(Mean(), (torch.zeros(1, 10),), buf, dynamo=False, input_names=["obs"], output_names=["q"])
    return buf.getvalue()


def post_policy(client: TestClient, token: str, data: bytes, filename: str, **fields: str):
    return client.post(
        "/v1/policies", files={"file": (filename, data, "application/octet-stream")}, data=fields, headers=bearer(token)
    )


def test_onnx_upload_is_the_cli_bundle_and_evaluates_under_pgd(stack, lattice_onnx) -> None:
    client, token, worker, _ = stack
    response = post_policy(client, token, lattice_onnx, "q.onnx", action_head="lattice")
    assert response.status_code == 201, response.text
    body = response.json()
    bundle, _ = onnx_bundle(lattice_onnx, action_head="lattice", filename="q.onnx")
    assert body["sha256"] == bundle.sha256 and body["manifest"]["action_head"] == "lattice"
    request = {"scenario": "preset:paper-4-targets", "policy": body["id"], "attacks": ["pgd"], "epsilons": [0.2]}
    job = client.post("/v1/evaluations", json={**request, "episodes": 2, "seed": 1}, headers=bearer(token)).json()
    assert worker.run_once()
    done = client.get(f"/v1/evaluations/{job['id']}", headers=bearer(token)).json()
    assert done["status"] == "succeeded", done["error"]
    report = done["result"]
    assert report == evaluate(PRESETS["paper-4-targets"], bundle, attacks=["pgd"], epsilons=[0.2], episodes=2, seed=1)
    assert report["certified_argmax_margin"] >= 0 and 0 <= report["conditions"][1]["argmax_flip_rate"] <= 1


def test_bad_uploads_are_422s_naming_the_field(stack, lattice_onnx) -> None:
    client, token, _, _ = stack
    # A polar head needs 2M outputs: 125 is not.
    body = assert_problem(post_policy(client, token, lattice_onnx, "q.onnx"), 422)
    assert "125 outputs" in body["detail"] and body["errors"][0]["field"] == "body.file"
    softmax = helper.make_model(
        helper.make_graph(
            [helper.make_node("MatMul", ["x", "w"], ["m"]), helper.make_node("Softmax", ["m"], ["y"])],
            "g",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["b", 10])],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["b", 6])],
            initializer=[numpy_helper.from_array(np.ones((10, 6), dtype=np.float32), "w")],
        )
    ).SerializeToString()
    body = assert_problem(post_policy(client, token, softmax, "s.onnx"), 422)
    assert "'Softmax'" in body["detail"]
    body = assert_problem(post_policy(client, token, lattice_onnx, "q.onnx", action_head="argmax"), 422)
    assert body["errors"][0]["field"] == "body.action_head"
    body = assert_problem(post_policy(client, token, b"junk", "p.safetensors", action_head="lattice"), 422)
    assert body["errors"][0]["field"] == "body.action_head"
    body = assert_problem(post_policy(client, token, b"\x08\x07junk", "p.bin", format="onnx"), 422)
    assert "not an ONNX model" in body["detail"]


def test_dashboard_uploads_onnx_and_shows_the_margin_and_flips(stack, lattice_onnx) -> None:
    client, token, worker, _ = stack
    signed = client.post("/ui/signin", data={"api_key": token, "next": "/ui/new"}, follow_redirects=False)
    assert signed.status_code == 303
    page = client.get("/ui/new").text
    csrf = re.search(r'name="csrf" value="([^"]+)"', page).group(1)  # type: ignore[union-attr]
    assert 'accept=".safetensors,.onnx"' in page and 'value="lattice"' in page
    uploaded = client.post(
        "/ui/policies",
        data={"csrf": csrf, "action_head": "lattice"},
        files={"file": ("q.onnx", lattice_onnx)},
        follow_redirects=False,
    )
    assert uploaded.status_code == 303, uploaded.text
    page = client.get(uploaded.headers["location"]).text
    policy = re.search(r"Uploaded policy <code>(po_\w+)</code>", page).group(1)  # type: ignore[union-attr]
    form = {
        "csrf": csrf,
        "policy": policy,
        "scenario": "preset:paper-4-targets",
        "attacks": ["uniform"],
        "epsilons": "0.2",
        "episodes": "2",
        "seed": "1",
        "idempotency_key": "lattice-ui",
    }
    started = client.post("/ui/evaluations", data=form, follow_redirects=False)
    assert started.status_code == 303, started.text
    assert worker.run_once()
    page = client.get(started.headers["location"]).text
    assert 'id="argmax-margin"' in page and "Argmax flips" in page


def test_the_client_uploads_onnx_with_a_head(stack, lattice_onnx) -> None:
    from harvest_client import HarvestClient

    client, token, _, _ = stack
    policy = HarvestClient(token=token, http=client).upload_policy(lattice_onnx, "q.onnx", action_head="lattice")
    assert policy.manifest.action_head == "lattice" and policy.manifest.n_agents == 3
