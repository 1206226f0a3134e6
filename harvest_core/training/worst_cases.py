"""The adversarial option of training under disruptions (RARL, Pinto et al. 2017; RRLS's
worst case over uncertainty sets): every `adversarial_every` updates, the current
deterministic policy is evaluated on
- vertices of each `environment-uniform:r` component's box {1 - r, 1 + r}^(P x T): all of
  them when there are at most `adversarial_vertices`, else that many drawn at random plus the
  worst kept from the last search (so a bad vertex, once found, is not forgotten by chance);
- every failure case of each `failure:f` component: agent j stopping at max(1, ceil(f N0)).
The `adversarial_keep` vertices with the highest ECT and the worst agent become the mixture's
`WorstCases`, which its draw replays at `adversarial_share`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from harvest_core.training.disruption_mixture import ENV_PARAMETERS, Mixture, RowDisruptions, failure_step, undisrupted

EvaluateRows = Callable[[RowDisruptions], Tensor]
"""ECT (V,) float64 of the current deterministic policy on V rows with the given disruptions."""


def box_vertices(
    r: float, n_targets: int, limit: int, generator: torch.Generator, kept: Tensor | None = None
) -> Tensor:
    """Vertices of {1 - r, 1 + r}^(P x T) to evaluate, (V, P, T) float64: every vertex (in the
    order of their binary index, bit b of vertex v at flat position b) when 2^(P T) <= limit,
    else `limit` random ones followed by `kept`."""
    dims = len(ENV_PARAMETERS) * n_targets
    if 2**dims <= limit:
        index = torch.arange(2**dims, dtype=torch.int64)
        bits = (index[:, None] >> torch.arange(dims, dtype=torch.int64)) & 1
    else:
        bits = torch.randint(0, 2, (limit, dims), generator=generator)
    vertices = (1 - r + 2 * r * bits.to(torch.float64)).view(-1, len(ENV_PARAMETERS), n_targets)
    if kept is not None and 2**dims > limit:
        vertices = torch.cat([vertices, kept])
    return vertices


def search(
    mixture: Mixture, evaluate: EvaluateRows, generator: torch.Generator, nominal_steps: int
) -> dict[str, float]:
    """One adversarial search (module docstring); updates mixture.worst and returns, per
    component, the worst ECT found and the mean over what was evaluated (for the curve)."""
    cfg, m, t = mixture.cfg, mixture.n_agents, mixture.n_targets
    found: dict[str, float] = {}
    for index, (name, eps) in enumerate(mixture.components):
        if name == "environment-uniform":
            vertices = box_vertices(eps, t, cfg.adversarial_vertices, generator, mixture.worst.factors.get(index))
            rows = undisrupted(vertices.shape[0], m, t)._replace(factors=vertices)
            ect = evaluate(rows)
            order = torch.argsort(ect, descending=True, stable=True)[: cfg.adversarial_keep]
            mixture.worst.factors[index], mixture.worst.ects[index] = vertices[order], ect[order]
        elif name == "failure":
            agents = torch.arange(m, dtype=torch.int64)
            rows = undisrupted(m, m, t)._replace(
                failure_agent=agents, failure_step=torch.full((m,), failure_step(eps, nominal_steps))
            )
            ect = evaluate(rows)
            order = torch.argsort(ect, descending=True, stable=True)[:1]
            mixture.worst.agents[index], mixture.worst.ects[index] = agents[order], ect[order]
        else:
            continue
        # Keyed like the evaluation set's columns (eval_NAME:EPS), so that two components of
        # one name (environment-uniform at two radii) keep a column each.
        found[f"worst_{name}:{eps:g}"] = float(ect.max())
        found[f"mean_{name}:{eps:g}"] = float(ect.mean())
    return found
