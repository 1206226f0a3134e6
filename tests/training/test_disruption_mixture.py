"""The training mixture of SPEC §6b disruptions: its components' meanings of epsilon, the
per-row draw, and the replacement of the rows that restart."""

import math

import pytest
import torch

from harvest_core.training.config import DisruptionConfig, parse_component
from harvest_core.training.disruption_mixture import NOMINAL, Mixture, failure_step, undisrupted
from harvest_core.training.worst_cases import search


@pytest.mark.parametrize(
    "text, parsed",
    [
        ("environment-uniform:0.15", ("environment-uniform", 0.15)),
        ("failure:1", ("failure", 1.0)),
        ("delay:2", ("delay", 2.0)),
        ("dropout:0", ("dropout", 0.0)),
        ("action-uniform:0.05", ("action-uniform", 0.05)),
        ("uniform:0.05", ("uniform", 0.05)),
    ],
)
def test_components_parse_with_their_meaning(text, parsed):
    assert parse_component(text) == parsed


@pytest.mark.parametrize(
    "text, words",
    [
        ("delay:1.5", "whole number"),
        ("delay:0", "whole number"),
        ("dropout:1", "[0, 1)"),
        ("environment-uniform:1", "[0, 1)"),
        ("failure:0", "(0, 1]"),
        ("failure:1.2", "(0, 1]"),
        ("action-uniform:-0.1", ">= 0"),
        ("uniform:nan", ">= 0"),
        ("environment-worst:0.1", "adversarial"),
        ("pgd:0.05", "--smooth"),
        ("delay", "NAME:EPS"),
        ("delay:x", "not a number"),
    ],
)
def test_components_outside_their_meaning_are_refused(text, words):
    with pytest.raises(ValueError, match=None) as info:
        parse_component(text)
    assert words in str(info.value) and "\n" not in str(info.value)


def _mixture(components, **kw):
    return Mixture(DisruptionConfig(tuple(components), **kw), n_agents=3, n_targets=4)


def test_draw_follows_the_nominal_share_and_picks_components_uniformly():
    mix = _mixture(["environment-uniform:0.2", "failure:0.5", "delay:1", "action-uniform:0.05"], nominal_share=0.2)
    rows = 20_000
    d = mix.draw(rows, torch.Generator().manual_seed(0), nominal_steps=12)
    share = (d.component == NOMINAL).double().mean().item()
    assert abs(share - 0.2) < 4 * math.sqrt(0.2 * 0.8 / rows)
    for index in range(4):
        p = (d.component == index).double().mean().item()
        assert abs(p - 0.2) < 4 * math.sqrt(0.2 * 0.8 / rows)


def test_each_row_carries_only_its_component():
    mix = _mixture(["environment-uniform:0.2", "failure:0.5", "delay:1", "action-uniform:0.05", "dropout:0.3"])
    d = mix.draw(4000, torch.Generator().manual_seed(1), nominal_steps=13)
    env, fail, delay, act, drop = (d.component == i for i in range(5))
    off_env = ~env
    assert torch.all(d.factors[off_env] == 1)
    assert torch.all((d.factors[env] >= 0.8) & (d.factors[env] <= 1.2))
    # Independent factors per row, parameter and target: not one draw shared across the batch.
    assert d.factors[env].std(dim=0).min() > 0.1
    assert torch.all(d.failure_agent[~fail] == -1) and torch.all(d.failure_step[~fail] == 0)
    assert set(d.failure_agent[fail].tolist()) == {0, 1, 2}
    assert torch.all(d.failure_step[fail] == failure_step(0.5, 13)) and failure_step(0.5, 13) == 7
    assert torch.all(d.delay[delay] == 1) and torch.all(d.delay[~delay] == 0)
    assert torch.all(d.action_noise[act] == 0.05) and torch.all(d.action_noise[~act] == 0)
    assert torch.all(d.dropout[drop] == 0.3) and torch.all(d.dropout[~drop] == 0)
    assert torch.all(d.obs_noise == 0)


def test_failure_step_is_specs():
    assert failure_step(0.01, 12) == 1  # max(1, ceil(f N0))
    assert failure_step(0.5, 12) == 6
    assert failure_step(1.0, 12) == 12


def test_draw_is_a_function_of_the_generator():
    mix = _mixture(["environment-uniform:0.1", "failure:0.3"])
    a = mix.draw(64, torch.Generator().manual_seed(5), 12)
    b = mix.draw(64, torch.Generator().manual_seed(5), 12)
    c = mix.draw(64, torch.Generator().manual_seed(6), 12)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_where_replaces_only_the_restarting_rows():
    mix = _mixture(["environment-uniform:0.3"], nominal_share=0.0)
    old = undisrupted(6, 3, 4)
    fresh = mix.draw(6, torch.Generator().manual_seed(2), 12)
    mask = torch.tensor([True, False, True, False, False, True])
    new = old.where(mask, fresh)
    for field_new, field_old, field_fresh in zip(new, old, fresh, strict=True):
        assert torch.equal(field_new[mask], field_fresh[mask])
        assert torch.equal(field_new[~mask], field_old[~mask])


def test_worst_cases_are_replayed_at_the_adversarial_share():
    mix = _mixture(["environment-uniform:0.1", "failure:0.5"], nominal_share=0.0, adversarial_share=0.5)
    vertex = torch.full((1, 3, 4), 0.9, dtype=torch.float64)
    mix.worst.factors[0] = vertex
    mix.worst.agents[1] = torch.tensor([2])
    d = mix.draw(8000, torch.Generator().manual_seed(3), 12)
    env, fail = d.component == 0, d.component == 1
    replayed_env = (d.factors[env] == 0.9).all(dim=(1, 2)).double().mean().item()
    assert abs(replayed_env - 0.5) < 0.05
    # Half replay agent 2, the other half draw uniformly (a third of them agent 2 too).
    assert abs((d.failure_agent[fail] == 2).double().mean().item() - (0.5 + 0.5 / 3)) < 0.05


def test_a_search_reports_each_environment_radius_in_its_own_column():
    """Two environment components (two radii) each get their worst and mean in the curve."""
    mix = _mixture(["environment-uniform:0.1", "environment-uniform:0.2"], nominal_share=0.0, adversarial_vertices=8)

    def evaluate(rows):  # the ECT grows with the data factor of target 0, so each box has its own worst
        return 10 * rows.factors[:, 2, 0]

    found = search(mix, evaluate, torch.Generator().manual_seed(0), nominal_steps=12)
    assert found["worst_environment-uniform:0.1"] == pytest.approx(11.0)
    assert found["worst_environment-uniform:0.2"] == pytest.approx(12.0)
    assert set(found) == {f"{s}_environment-uniform:{r}" for s in ("worst", "mean") for r in ("0.1", "0.2")}


def test_the_config_refuses_an_empty_or_all_nominal_mixture():
    with pytest.raises(ValueError, match="at least one"):
        DisruptionConfig(())
    with pytest.raises(ValueError, match="never disrupts"):
        DisruptionConfig(("delay:1",), nominal_share=1.0)
    with pytest.raises(ValueError, match="adversarial_share"):
        DisruptionConfig(("delay:1",), adversarial_share=1.5)
