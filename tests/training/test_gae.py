"""GAE against hand-computed cases, including termination vs truncation."""

import pytest
import torch

from harvest_core.training.gae import gae

G, L = 0.9, 0.8


def t(rows):
    return torch.tensor(rows, dtype=torch.float64)


def b(rows):
    return torch.tensor(rows, dtype=torch.bool)


def test_single_env_no_episode_end_bootstraps_from_last_next_value():
    r, v, nv = t([[1.0], [2.0]]), t([[0.5], [1.0]]), t([[1.0], [3.0]])
    adv, ret = gae(r, v, nv, b([[False], [False]]), b([[False], [False]]), G, L)
    d1 = 2.0 + G * 3.0 - 1.0  # 3.7
    d0 = 1.0 + G * 1.0 - 0.5  # 1.4
    assert adv[1, 0].item() == pytest.approx(d1)
    assert adv[0, 0].item() == pytest.approx(d0 + G * L * d1)
    assert torch.allclose(ret, adv + v)


def test_termination_drops_bootstrap_and_stops_recursion():
    # Step 0 terminates the episode; step 1 belongs to a new one.
    r, v, nv = t([[1.0], [2.0]]), t([[0.5], [1.0]]), t([[9.0], [3.0]])
    adv, _ = gae(r, v, nv, b([[True], [False]]), b([[True], [False]]), G, L)
    assert adv[0, 0].item() == pytest.approx(1.0 - 0.5)  # no G * 9, no later advantage
    assert adv[1, 0].item() == pytest.approx(2.0 + G * 3.0 - 1.0)


def test_truncation_bootstraps_from_real_successor_but_stops_recursion():
    r, v, nv = t([[1.0], [2.0]]), t([[0.5], [1.0]]), t([[9.0], [3.0]])
    adv, _ = gae(r, v, nv, b([[False], [False]]), b([[True], [False]]), G, L)
    assert adv[0, 0].item() == pytest.approx(1.0 + G * 9.0 - 0.5)
    assert adv[1, 0].item() == pytest.approx(2.0 + G * 3.0 - 1.0)


def test_envs_are_independent_and_lambda_one_gives_discounted_returns():
    r = t([[1.0, 0.0], [1.0, 0.0], [1.0, 5.0]])
    v = torch.zeros(3, 2, dtype=torch.float64)
    nv = torch.zeros(3, 2, dtype=torch.float64)
    term = b([[False, False], [False, False], [True, True]])
    adv, ret = gae(r, v, nv, term, term, 0.5, 1.0)
    assert ret[:, 0].tolist() == pytest.approx([1 + 0.5 + 0.25, 1 + 0.5, 1.0])
    assert ret[:, 1].tolist() == pytest.approx([1.25, 2.5, 5.0])


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError):
        gae(t([[1.0]]), t([[1.0, 2.0]]), t([[1.0]]), b([[False]]), b([[False]]), G, L)
