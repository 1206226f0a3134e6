"""The training loop: determinism, resume, improvement on a tiny scenario, bundle output."""

import dataclasses
import math

import pytest
import torch

from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.network import PolicyNetwork
from harvest_core.training.ppo import PPOConfig, make_network, nominal_ect, train
from harvest_core.training.rewards import PenaltyConfig
from harvest_core.training.smoothing import SmoothingConfig


def _params(net):
    return {k: v.clone() for k, v in net.state_dict().items()}


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_same_seed_bit_identical_other_seed_differs(tiny_scenario, tiny_config):
    a = train(tiny_scenario, tiny_config)
    b = train(tiny_scenario, tiny_config)
    assert _same(_params(a.net), _params(b.net))
    assert [r["train_ect"] for r in a.curve] == [r["train_ect"] for r in b.curve]
    c = train(tiny_scenario, dataclasses.replace(tiny_config, seed=4))
    assert not _same(_params(a.net), _params(c.net))


def test_smooth_run_is_deterministic_and_changes_training(tiny_scenario, tiny_config):
    cfg = dataclasses.replace(tiny_config, total_steps=16 * 16 * 3, smooth=SmoothingConfig(hidden=(8,)))
    a, b = train(tiny_scenario, cfg), train(tiny_scenario, cfg)
    assert _same(_params(a.net), _params(b.net))
    plain = train(tiny_scenario, dataclasses.replace(cfg, smooth=None))
    assert not _same(_params(a.net), _params(plain.net))
    # The smoothing term was computed (and its adversary moved the observations) in every
    # update of the smooth run, and in none of the plain one.
    assert all(math.isfinite(r["smooth_div"]) and r["smooth_div"] > 0 for r in a.curve), [
        r["smooth_div"] for r in a.curve
    ]
    assert all(math.isnan(r["smooth_div"]) for r in plain.curve), [r["smooth_div"] for r in plain.curve]


def test_resume_continues_bit_for_bit(tiny_scenario, tiny_config, tmp_path):
    cfg = dataclasses.replace(tiny_config, total_steps=16 * 16 * 4, keep_best=False, log_std_final=-2.0)
    whole = train(tiny_scenario, cfg)
    half = tmp_path / "half.ckpt.pt"
    stopped = train(tiny_scenario, cfg, checkpoint=half, stop_after=2)
    assert [r["update"] for r in stopped.curve] == [1, 2]
    resumed = train(tiny_scenario, cfg, resume=half)
    assert _same(_params(resumed.net), _params(whole.net))
    assert [r["update"] for r in resumed.curve] == [1, 2, 3, 4]
    assert [r["train_ect"] for r in resumed.curve] == [r["train_ect"] for r in whole.curve]


@pytest.mark.parametrize(("termination", "gain"), [("arrival", 3.0), ("data", 1.0)])
def test_training_improves_nominal_ect(tiny_scenario, tiny_config, termination, gain):
    scenario = tiny_scenario.model_copy(update={"termination": termination})
    # Under "arrival" finishing must beat failing: the authors' large weight on travel.
    penalty = PenaltyConfig(lambda_travel=20.0 if termination == "arrival" else 1.0)
    cfg = dataclasses.replace(tiny_config, total_steps=16 * 16 * 40, lr=1e-2, eval_every=5, penalty=penalty)
    before = nominal_ect(scenario, make_network(scenario, cfg))
    result = train(scenario, cfg)
    assert result.nominal_ect < before - gain, (before, result.nominal_ect)
    assert result.nominal_ect == nominal_ect(scenario, result.net)
    if termination == "data":
        # No plan beats flying straight home (2.5 at rho_max 1) while the data (1 at up to
        # 3.85 per unit time) comes in on the way: training gets within 1% of that bound.
        assert result.nominal_ect <= 2.5 * 1.01, result.nominal_ect


def test_bundle_loads_back_and_evaluates(tiny_scenario, tiny_config, tmp_path):
    result = train(tiny_scenario, dataclasses.replace(tiny_config, total_steps=16 * 16 * 2))
    _, data = result.net.to_bundle()
    path = tmp_path / "p.safetensors"
    path.write_bytes(data)
    bundle = load_bundle(path)
    bundle.check_scenario(tiny_scenario)
    assert "log_std" in bundle.tensors and "critic.0.weight" in bundle.tensors
    assert all(bundle.dtypes[k] == "F32" for k in bundle.tensors)
    net = PolicyNetwork.from_bundle(bundle)
    assert abs(nominal_ect(tiny_scenario, net) - result.nominal_ect) < 1e-4
    # The project's evaluator runs float32 bundles in float32, as the trainer does.
    from harvest_core.evaluation.evaluate import evaluate

    report = evaluate(tiny_scenario, bundle, episodes=1, seed=0)
    assert report["conditions"][0]["ect"]["mean"] == pytest.approx(result.nominal_ect, abs=1e-9)


def test_config_round_trips_through_dict():
    cfg = PPOConfig(smooth=SmoothingConfig(coef=3.0), hidden=(8, 8))
    assert PPOConfig.from_dict(cfg.to_dict()) == cfg
