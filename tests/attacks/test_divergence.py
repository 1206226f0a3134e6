"""D itself: the values the attacks maximise."""

from __future__ import annotations

import math

import pytest
import torch

from harvest_core.attacks.divergence import (
    displacement_divergence,
    gaussian_kl,
    make_divergence,
)
from harvest_core.errors import EvaluationError
from tests.attacks.attack_helpers import moving_network


def test_displacement_divergence_is_the_squared_distance_of_displacements():
    # One agent; polar_clip: (rho, alpha) = (o0 clipped, o1).
    clean = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    adv = torch.tensor([[0.5, math.pi / 2]], dtype=torch.float64)
    # (1, 0) vs (0, 0.5): |gap|^2 = 1 + 0.25
    assert float(displacement_divergence(clean, adv, "polar_clip", 1.0)) == pytest.approx(1.25)
    # rho beyond rho_max is clipped before the displacement is formed.
    far = torch.tensor([[7.0, 0.0]], dtype=torch.float64)
    assert float(displacement_divergence(clean, far, "polar_clip", 1.0)) == pytest.approx(0.0)


def test_displacement_divergence_sums_agents_and_keeps_the_batch():
    clean = torch.zeros(3, 4, dtype=torch.float64)
    adv = torch.tensor([[1.0, 0.0, 1.0, 0.0]] * 3, dtype=torch.float64)
    d = displacement_divergence(clean, adv, "polar_clip", 1.0)
    assert d.shape == (3,)
    assert torch.allclose(d, torch.full((3,), 2.0, dtype=torch.float64))


def test_kl_of_shared_std_gaussians():
    clean = torch.tensor([0.0, 1.0], dtype=torch.float64)
    adv = torch.tensor([1.0, 1.0], dtype=torch.float64)
    log_std = torch.tensor([math.log(2.0), 0.0], dtype=torch.float64)
    # 0.5 * (1 / 4) from the first component, nothing from the second.
    assert float(gaussian_kl(clean, adv, log_std)) == pytest.approx(0.125)


def test_kl_needs_log_std(paper4):
    with pytest.raises(EvaluationError, match="log_std"):
        make_divergence(moving_network(paper4), "kl", 1.0)
    fn = make_divergence(moving_network(paper4, with_log_std=True), "kl", 1.0)
    assert float(fn(torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64))) == pytest.approx(3.0)
