"""The dashboard draws SPEC §6c's bracket as a band over ε beside the attack curves, and only
when the report has the certified ECT."""

from __future__ import annotations

import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.evaluation.report import Report
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import Scenario
from service.ui.views import evaluation_charts

SCENARIO = {
    "name": "ui-certified",
    "targets": [{"position": [2.0, 2.0], "data": 1.0, "bandwidth": 1.0, "k": 0.7}],
    "agents": [{"start": [0.5, 0.5], "final": [4.0, 4.0]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 10,
    "arrive_tol": 0.05,
    "bounds": [[0, 6], [0, 6]],
}


def test_the_bracket_is_a_band_over_epsilon():
    scenario = Scenario.model_validate(SCENARIO)
    net = init_network(scenario, hidden=(8, 8), seed=1)
    with torch.no_grad():
        net.actor[-1].bias[0::2] = 0.6
    bundle, _ = net.to_bundle()
    asked = evaluate(scenario, bundle, attacks=["pgd"], epsilons=[0.005, 0.01], episodes=1, certify_ect=True)
    report = Report.model_validate(asked)
    assert report.model_dump(mode="json") == asked  # the certified fields survive a round trip
    chart = str(evaluation_charts(report, SCENARIO, 0)["ect"])
    assert "certified worst case" in chart and chart.count('class="band"') == 2  # pgd's CI and the bracket
    plain = Report.model_validate(evaluate(scenario, bundle, attacks=["pgd"], epsilons=[0.005], episodes=1))
    assert "certified worst case" not in str(evaluation_charts(plain, SCENARIO, 0)["ect"])
