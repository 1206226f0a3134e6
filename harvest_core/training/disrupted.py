"""Training under disruptions, wired to the batched env: the mixture's rows written into
`EnvState.disruption` (`BatchedEnv.disrupt`) at every start of a row, the deterministic
evaluation of given rows (the adversarial search's and the disrupted evaluation set's), and
the state of it all that a checkpoint keeps.

The policy acts on what the env's controller view gives it (SPEC §6b: the delayed or kept
observation; plus the `uniform` component's noise), never on the row's world parameters.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.disruption import NEVER
from harvest_core.sim.env import BatchedEnv, EnvState
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import Scenario
from harvest_core.training.config import DisruptionConfig
from harvest_core.training.disruption_mixture import Mixture, RowDisruptions
from harvest_core.training.worst_cases import search

# The disrupted evaluation set and the adversarial search draw from generators of their own,
# seeded from the run's seed, so that they neither move with nor move the training draws.
EVAL_SEED_OFFSET, SEARCH_SEED_OFFSET = 3_000_017, 4_000_037


# The adapted share of undisrupted episodes stays under this, so that every component keeps
# being trained on.
MAX_NOMINAL_SHARE = 0.95


def apply_rows(env: BatchedEnv, state: EnvState, index: Tensor | None, rows: RowDisruptions) -> EnvState:
    """`state` with `rows` (L rows) written on the batch rows `index` (L,) (None: every row)."""
    count, agents = int(rows.component.shape[0]), int(env.tensors.starts.shape[0])
    stop = torch.full((count, agents), NEVER, dtype=torch.int64)
    failing = (rows.failure_agent >= 0).nonzero().squeeze(1)
    stop[failing, rows.failure_agent[failing]] = rows.failure_step[failing]
    return env.disrupt(
        state,
        index,
        k_factor=rows.factors[:, 0],
        bandwidth_factor=rows.factors[:, 1],
        data_factor=rows.factors[:, 2],
        stop_step=stop,
        delay=rows.delay,
        dropout=rows.dropout,
        action_noise=rows.action_noise,
    )


def observation_noise(seen: Tensor, width: Tensor, generator: torch.Generator) -> Tensor:
    """The `uniform` component: seen + U[-w, w] per component, w (L,) per row (0: none)."""
    if not bool((width > 0).any()):
        return seen
    u = torch.rand(seen.shape, generator=generator, dtype=seen.dtype)
    return seen + (2 * u - 1) * width[:, None].to(seen.dtype)


@torch.no_grad()
def evaluate_rows(scenario: Scenario, net: PolicyNetwork, rows: RowDisruptions, generator: torch.Generator) -> Tensor:
    """ECT (L,) of the deterministic (mean-action) policy on L episodes with the given
    disruptions, at the scenario's own max_steps, on the exact simulator (tau_i solved)."""
    count = int(rows.component.shape[0])
    env = BatchedEnv(scenario, count)
    state = apply_rows(env, env.initial_state(), None, rows)
    head = net.manifest.action_head
    width = rows.obs_noise

    def act(seen: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        return polar_action(net.mean_output(observation_noise(seen, width[episodes], generator)), head, env.rho_max)

    return env.outcome(play(env, act, state, generator)).ect


class DisruptedTraining:
    """The mixture of a run, the rows it has drawn, and its evaluation set (see the config)."""

    def __init__(self, scenario: Scenario, cfg: DisruptionConfig, rows: int, seed: int, nominal_steps: int):
        self.scenario, self.cfg = scenario, cfg
        self.mixture = Mixture(cfg, scenario.n_agents, scenario.n_targets)
        self.nominal_steps = nominal_steps
        self.seed = seed
        self.search_gen = torch.Generator().manual_seed(seed + SEARCH_SEED_OFFSET)
        self.rows: RowDisruptions | None = None
        self.batch = rows

    def start(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        """Every row of the training batch gets its first draw."""
        self.rows = self.mixture.draw(self.batch, generator, self.nominal_steps)
        return apply_rows(env, state, None, self.rows)

    def restart(self, env: BatchedEnv, state: EnvState, index: Tensor, generator: torch.Generator) -> EnvState:
        """The rows `index` (L,) int64 (they have just been reset) draw again. The draw is made
        for the whole batch, so that a row's draw does not depend on which others restart."""
        assert self.rows is not None
        fresh = self.mixture.draw(self.batch, generator, self.nominal_steps)
        mask = torch.zeros(self.batch, dtype=torch.bool)
        mask[index] = True
        self.rows = self.rows.where(mask, fresh)
        return apply_rows(env, state, index, self.rows.rows(index))

    def evaluation_set(self) -> RowDisruptions:
        """The fixed disrupted evaluation set: the same draw at every evaluation (its failure
        step follows the current N0), without nominal rows (the nominal episode is apart)."""
        gen = torch.Generator().manual_seed(self.seed + EVAL_SEED_OFFSET)
        mixture = Mixture(DisruptionConfig(self.cfg.components, nominal_share=0.0), *self._shape())
        return mixture.draw(self.cfg.eval_episodes, gen, self.nominal_steps)

    def evaluate(self, net: PolicyNetwork) -> dict[str, float]:
        """Mean ECT of the evaluation set, per component and over all, and the completion rate."""
        rows = self.evaluation_set()
        gen = torch.Generator().manual_seed(self.seed + EVAL_SEED_OFFSET + 1)
        ect = evaluate_rows(self.scenario, net, rows, gen)
        out = {"eval_disrupted_ect": float(ect.mean())}
        for index, (name, eps) in enumerate(self.mixture.components):
            here = rows.component == index
            if bool(here.any()):
                out[f"eval_{name}:{eps:g}"] = float(ect[here].mean())
        return out

    def search(self, net: PolicyNetwork) -> dict[str, float]:
        """One adversarial search (worst_cases.search) against the current policy."""
        gen = self.search_gen

        def evaluate(rows: RowDisruptions) -> Tensor:
            return evaluate_rows(self.scenario, net, rows, gen)

        return search(self.mixture, evaluate, gen, self.nominal_steps)

    def adapt_nominal_share(self, nominal_ect: float) -> float:
        """One dual step of the constraint nominal ECT <= best_nominal_max (a Lagrangian, as for
        the paper's terminal constraint): the share of undisrupted episodes rises while the
        policy's nominal ECT is over the cap and falls back towards the configured share under
        it, by nominal_share_step x the relative excess, within [nominal_share, 0.95]. Returns
        the share the next draws use."""
        cfg = self.cfg
        if cfg.nominal_share_step and cfg.best_nominal_max is not None:
            excess = nominal_ect / cfg.best_nominal_max - 1
            share = self.mixture.nominal_share + cfg.nominal_share_step * excess
            self.mixture.nominal_share = min(max(share, cfg.nominal_share), MAX_NOMINAL_SHARE)
        return self.mixture.nominal_share

    def _shape(self) -> tuple[int, int]:
        return self.scenario.n_agents, self.scenario.n_targets

    def payload(self) -> dict[str, Any]:
        return {
            "rows": None if self.rows is None else list(self.rows),
            "worst": self.mixture.worst.state(),
            "nominal_steps": self.nominal_steps,
            "search_rng": self.search_gen.get_state(),
            "nominal_share": self.mixture.nominal_share,
        }

    def restore(self, saved: dict[str, Any]) -> None:
        self.rows = None if saved["rows"] is None else RowDisruptions(*saved["rows"])
        self.mixture.worst.restore(saved["worst"])
        self.nominal_steps = int(saved["nominal_steps"])
        self.search_gen.set_state(saved["search_rng"])
        self.mixture.nominal_share = float(saved.get("nominal_share", self.cfg.nominal_share))
