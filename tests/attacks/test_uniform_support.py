"""`uniform` with support "positive" (U[0, eps), the authors' noise) beside the symmetric default."""

from __future__ import annotations

import json

import pytest
import torch

from harvest_cli.main import main
from harvest_core.attacks.uniform import UniformNoise
from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.sim.scenario import PRESETS


def draws(support: str, n: int = 20_000) -> torch.Tensor:
    obs = torch.zeros(n, 7, dtype=torch.float64)
    return UniformNoise(0.05, support).perturb(obs, torch.Generator().manual_seed(0))


def test_positive_support_stays_in_zero_to_epsilon_and_symmetric_is_centred() -> None:
    pos, sym = draws("positive"), draws("symmetric")
    assert float(pos.min()) >= 0.0 and float(pos.max()) < 0.05
    assert float(pos.mean()) == pytest.approx(0.025, abs=5e-4)
    assert float(sym.min()) < -0.049 and float(sym.max()) > 0.049
    assert float(sym.mean()) == pytest.approx(0.0, abs=5e-4)


def test_support_is_a_setting_of_the_evaluation(moving_bundle) -> None:
    scenario = PRESETS["paper-4-targets"]
    common = {"attacks": ["uniform"], "epsilons": [0.05], "episodes": 4, "seed": 1}
    default = evaluate(scenario, moving_bundle, **common)
    positive = evaluate(scenario, moving_bundle, **common, attack_settings={"uniform": {"support": "positive"}})
    assert default["conditions"][1]["attack_settings"] == {"support": "symmetric", "components": "all"}
    assert positive["conditions"][1]["attack_settings"] == {"support": "positive", "components": "all"}
    assert default["conditions"][1]["ect"] != positive["conditions"][1]["ect"]
    with pytest.raises(EvaluationError, match="support"):
        evaluate(scenario, moving_bundle, **common, attack_settings={"uniform": {"support": "both"}})


def test_cli_takes_the_support(moving_policy_file, capsys) -> None:
    args = [
        "evaluate",
        "--scenario",
        "preset:paper-4-targets",
        "--policy",
        str(moving_policy_file),
        "--attack",
        "uniform",
        "--epsilon",
        "0.025",
        "--episodes",
        "2",
        "--attack-settings",
        '{"uniform": {"support": "positive"}}',
    ]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["conditions"][1]["attack_settings"] == {"support": "positive", "components": "all"}
    assert main([*args[:-1], '{"uniform": {"support": "up"}}']) == 2
    assert "support" in capsys.readouterr().err
