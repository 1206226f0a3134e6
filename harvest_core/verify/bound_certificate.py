"""Re-checking a certificate of `harvest bound` (`lower_bound`), from the scenario alone.

A certificate claims "no schedule reaches ECT < horizon". The check rebuilds what the claim
rests on instead of trusting any number in it except the multipliers (any lambda >= 0 is a valid
choice, so they need no trust): the required data, the grid's cover of every reachable
position, each agent's dynamic programme under lambda, and the final inequality
sum_j V_j(lambda) < sum_i lambda_i required_i.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from harvest_core.sim.scenario import Scenario
from harvest_core.verify.lower_bound import PROOF_MARGIN
from harvest_core.verify.relaxation import Grid, Relaxation, allowed_cells, covers, required_data


class CertificateError(ValueError):
    """The certificate does not prove its claim (the message says which check failed)."""


def _grid(certificate: dict[str, Any]) -> Grid:
    spec = certificate["grid"]
    (x0, y0), delta, (nx, ny) = spec["origin"], float(spec["cell"]), spec["shape"]
    if not (delta > 0 and int(nx) >= 1 and int(ny) >= 1):
        raise CertificateError("grid: cell must be > 0 and shape positive")
    return Grid(float(x0), float(y0), delta, int(nx), int(ny))


def verify_certificate(scenario: Scenario, certificate: dict[str, Any]) -> float:
    """Re-check `certificate` against `scenario`; returns the horizon it proves.

    Raises:
        CertificateError: a check fails (the claim is then not proved by this certificate).
    """
    kind = certificate.get("kind")
    horizon = float(certificate["horizon"])
    if kind == "one-step":
        # Every episode runs at least one step (SPEC §4: done is decided after step n >= 1).
        if horizon > 1.0:
            raise CertificateError("one-step: proves at most 1")
        return horizon
    if horizon > scenario.max_steps:
        raise CertificateError("horizon above max_steps: an episode cut there may end sooner")
    steps = math.ceil(horizon) - 1
    if int(certificate["steps"]) != steps:
        raise CertificateError(f"steps must be ceil(horizon) - 1 = {steps}")
    grid = _grid(certificate)
    if not covers(grid, scenario, horizon):
        raise CertificateError("grid does not cover every position an agent may reach")
    relaxation = Relaxation(scenario, grid, horizon)
    masks = [allowed_cells(scenario, grid, j, horizon) for j in range(scenario.n_agents)]
    if kind == "unreachable":
        j = int(certificate["agent"])
        value, _ = relaxation.agent_bound(j, np.zeros(scenario.n_targets), masks[j])
        if value != -np.inf:
            raise CertificateError(f"agent {j} has a cell path: not unreachable")
        return horizon
    if kind != "lagrangian":
        raise CertificateError(f"unknown certificate kind {kind!r}")
    lam = np.asarray(certificate["multipliers"], dtype=np.float64)
    if lam.shape != (scenario.n_targets,) or not np.all(np.isfinite(lam)) or np.any(lam < 0):
        raise CertificateError("multipliers: one finite number >= 0 per target")
    req = required_data(scenario)
    lam = np.where(req > 0, lam, 0.0)  # a target with nothing to harvest constrains nothing
    weighted = float(lam @ req)
    total = 0.0
    for j in range(scenario.n_agents):
        value, _ = relaxation.agent_bound(j, lam, masks[j])
        total += value
    if not total <= (1.0 - PROOF_MARGIN) * weighted:
        raise CertificateError(
            f"sum of the agents' bounds {total!r} is not below the weighted requirement {weighted!r}"
        )
    return horizon
