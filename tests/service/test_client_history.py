"""harvest_client's policy tags and per-episode CSV, against the app in process."""

from __future__ import annotations

import pytest

from harvest_client import Conflict, HarvestClient, InvalidRequest
from harvest_core.policies.bundle import bundle_bytes
from harvest_core.policies.network import init_bundle
from harvest_core.sim.scenario import PRESETS
from tests.service.api_helpers import TestClient


def test_tags_upload_list_and_ensure(client: TestClient, token: str, policy_bytes: bytes) -> None:
    api = HarvestClient(token=token, http=client)
    v1 = api.upload_policy(policy_bytes, "p.safetensors", name="ppo", version="1")
    assert (v1.name, v1.version) == ("ppo", "1")
    same, uploaded = api.ensure_policy(policy_bytes, name="ppo", version="1")
    assert same.id == v1.id and not uploaded
    other = bundle_bytes(init_bundle(PRESETS["paper-4-targets"], seed=1))
    v2, uploaded = api.ensure_policy(other, "q.safetensors", name="ppo", version="2")
    assert uploaded and v2.version == "2"
    untagged, uploaded = api.ensure_policy(policy_bytes)  # the untagged lookup finds any row of these bytes
    assert not uploaded and untagged.sha256 == v1.sha256
    assert [p.id for p in api.iter_policies(name="ppo")] == [v2.id, v1.id]
    assert [p.id for p in api.list_policies(name="ppo", version="1").items] == [v1.id]
    with pytest.raises(Conflict):
        api.upload_policy(other, name="ppo", version="1")
    with pytest.raises(InvalidRequest) as bad:
        api.upload_policy(policy_bytes, name="no spaces")
    assert bad.value.fields == ["body.name"]


def test_episodes_csv_before_success_is_a_conflict(client: TestClient, token: str, policy_bytes: bytes) -> None:
    api = HarvestClient(token=token, http=client)
    policy = api.upload_policy(policy_bytes)
    job = api.create_evaluation("preset:paper-4-targets", policy.id, episodes=2)
    with pytest.raises(Conflict):
        api.get_episodes_csv(job.id, attack="none", epsilon=0.0)
