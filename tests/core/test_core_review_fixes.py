"""Behaviours added after review: each names the failure it guards against."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from harvest_core.errors import EvaluationCancelled, EvaluationError, ScenarioError
from harvest_core.evaluate import check_request, evaluate
from harvest_core.policy import init_network
from harvest_core.scenario import PRESETS, parse_scenario
from harvest_core.simulate import simulate


def test_epsilons_without_an_attack_are_refused(moving_bundle):
    with pytest.raises(EvaluationError, match="no attack"):
        evaluate(PRESETS["paper-4-targets"], moving_bundle, epsilons=[0.05], episodes=2)


def test_kl_without_log_std_is_refused_before_running(moving_bundle):
    assert "log_std" not in moving_bundle.tensors
    with pytest.raises(EvaluationError, match="log_std"):
        check_request(["pgd"], [0.05], {"pgd": {"divergence": "kl"}}, None, moving_bundle)
    check_request(["pgd"], [0.05], {"pgd": {"divergence": "kl"}})  # without the bundle: not knowable


def test_tiny_epsilon_is_not_a_budget_violation(moving_bundle):
    # x + delta rounds to the float grid of x: one ulp of x exceeds a 1e-16 budget.
    report = evaluate(PRESETS["paper-4-targets"], moving_bundle, attacks=["uniform"], epsilons=[1e-16], episodes=2)
    assert report["conditions"][1]["epsilon"] == 1e-16


def test_non_finite_policy_output_is_named_as_such():
    scenario = PRESETS["paper-4-targets"]
    net = init_network(scenario, seed=0)
    net.actor[-1].weight.data.fill_(1e38)
    net.actor[-1].bias.data.fill_(1e38)
    bundle, _ = net.to_bundle()
    with pytest.raises(EvaluationError, match="policy's output is not finite"):
        evaluate(scenario, bundle, episodes=1)


def test_underflowing_rate_is_an_error_not_a_null_ect():
    data = PRESETS["paper-4-targets"].model_dump(mode="json")
    data["targets"][0]["bandwidth"] = 1e-320
    # Refused at validation now (issue 12: every number valid for the whole pipeline)...
    with pytest.raises(ScenarioError, match=r"targets\[0\]\.bandwidth"):
        parse_scenario(data)
    # ...and a scenario built around the validation still fails with a clear error, not a null ECT.
    preset = PRESETS["paper-4-targets"]
    weak = preset.model_copy(update={"targets": [preset.targets[0].model_copy(update={"bandwidth": 1e-320}), *preset.targets[1:]]})
    with pytest.raises(EvaluationError, match="not finite"):
        simulate(weak, [])


def test_cancel_stops_the_learned_adversary_while_it_trains(moving_bundle):
    polls = {"n": 0}

    def should_cancel() -> bool:
        polls["n"] += 1
        return polls["n"] > 3  # the first polls pass; the first training step then cancels

    settings = {"learned": {"iterations": 50, "grad_steps": 1000}}
    with pytest.raises(EvaluationCancelled):
        evaluate(PRESETS["paper-4-targets"], moving_bundle, attacks=["learned"], epsilons=[0.05], episodes=2,
                 attack_settings=settings, should_cancel=should_cancel)
    assert polls["n"] < 20  # it stopped at once, not after 50 x 1000 steps


def test_harvest_core_imports_no_web_sql_or_queue_code():
    code = (
        "import sys, harvest_core.evaluate, harvest_core.perturbations, harvest_core.simulate, "
        "harvest_core.reference, harvest_core.gate\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in {'fastapi', 'sqlalchemy', 'starlette', 'uvicorn', 'workers', 'service', 'alembic', 'psycopg'}]\n"
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"harvest_core pulled in: {done.stdout.strip()} {done.stderr[-300:]}"


def test_completion_instant_of_a_row_does_not_depend_on_its_batch():
    from harvest_core.channel import completion_instant, harvest_along

    gen = torch.Generator().manual_seed(0)
    start = torch.rand(6, 3, 2, generator=gen, dtype=torch.float64) * 10
    end = start + torch.rand(6, 3, 2, generator=gen, dtype=torch.float64) - 0.5
    tgt = torch.rand(6, 2, generator=gen, dtype=torch.float64) * 10
    bw = torch.full((6,), 1.0, dtype=torch.float64)
    k = torch.full((6,), 0.7, dtype=torch.float64)
    total = harvest_along(start, end, tgt[:, None, None, :], bw[:, None, None], k[:, None, None], 0.5).sum((-2, -1))
    rem = total * torch.linspace(0.05, 0.95, 6, dtype=torch.float64)
    together = completion_instant(start, end, tgt, bw, k, 0.5, rem, total)
    alone = torch.cat([completion_instant(start[i:i + 1], end[i:i + 1], tgt[i:i + 1], bw[i:i + 1], k[i:i + 1], 0.5, rem[i:i + 1], total[i:i + 1]) for i in range(6)])
    assert torch.equal(together, alone)
