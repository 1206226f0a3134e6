"""Fit an adversary mu_phi(x) = x + eps tanh(g_phi(x)) to a per-observation attack's most
damaging training episode: a warm start for `optimal` from the cheaper attacks' directions.

`pgd` and `critic` choose a perturbation per observation (from a random start), so their
episodes differ and some hurt much more than the mean; none of them is of mu_phi's form, so
the ES cannot start from them directly. But the policy, the step and the scenario's start are
deterministic: an adversary that returns, at each state of one such episode, the perturbation
the attack chose there, flies that same episode again. So we roll out `episodes` training
episodes under the attack (the attacker's own rollouts, drawn from the condition's generator),
take the one with the largest exact ECT, and regress g_phi's pre-activation onto
atanh(delta / eps) on its states (a few dozen points: an MLP of the `learned` size fits them
almost exactly). Regressing the pre-activation, not tanh's output, keeps the gradient alive
where the target is at a corner of the ball (|delta| = eps, where pgd and critic mostly end);
the target is clipped to 0.999 eps, 1e-3 eps from the corner, close enough that the episode
replays (measured: the critic episode of 17.04 on paper-5-targets at eps 0.05 replays at 17.04,
where a clip of 0.99 replays at 16.04).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext
from harvest_core.attacks.learned import Adversary
from harvest_core.policies.network import polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import run_episodes

TARGET_CLIP = 0.999  # |tanh(g)| target; atanh(0.999) = 3.8, a well-conditioned regression


def features(adversary: Adversary, obs: Tensor) -> Tensor:
    """The last hidden layer of g_phi (what its output layer acts on: the part `optimal`'s
    ES searches).  (n, 2M + T) -> (n, hidden[-1])"""
    h = (obs.to(adversary.obs_shift.dtype) - adversary.obs_shift) / adversary.obs_scale
    for k in range(len(adversary.layers) - 1):  # by index: a ModuleList slice is a new module
        h = adversary.activation(adversary.layers[k](h))
    return h


def pre_activation(adversary: Adversary, obs: Tensor) -> Tensor:
    """g_phi(z), before the tanh.  (n, 2M + T) -> (n, 2M + T)"""
    return adversary.layers[-1](features(adversary, obs))


def most_damaging_episode(
    attack: Attack, context: AttackContext, episodes: int, progress: Callable[[float], None]
) -> tuple[Tensor, Tensor, float]:
    """Roll out `episodes` episodes under `attack` (its default settings); the true states and
    the perturbation directions delta / eps of the one with the largest exact ECT (the first
    of equal ones), and that ECT.  -> (n, 2M + T), (n, 2M + T), float"""
    network, eps = context.network, context.epsilon
    env = BatchedEnv(context.env.scenario, episodes, device=context.env.device)
    perturbation = attack.build(
        AttackContext(network, env, eps, context.generator, components=context.components), attack.settings_model()
    )
    head = network.manifest.action_head
    seen: list[tuple[Tensor, Tensor, Tensor]] = []

    def act(obs: Tensor, rows: Tensor, n: int) -> tuple[Tensor, Tensor]:
        obs_hat = perturbation.perturb(obs, context.generator)
        seen.append((obs, (obs_hat - obs) / eps, rows))
        progress((n + 1) / env.max_steps)
        with torch.no_grad():
            return polar_action(network.mean_output(obs_hat), head, env.rho_max)

    final = env.initial_state()
    for transition in run_episodes(env, act, final):
        final = transition.state
    ect = env.outcome(final).ect
    best = int(ect.argmax())
    obs, directions, rows = (torch.cat(parts) for parts in zip(*seen, strict=True))
    keep = rows == best
    return obs[keep], directions[keep], float(ect[best])


def fit_directions(
    adversary: Adversary,
    obs: Tensor,
    directions: Tensor,
    steps: int,
    progress: Callable[[float], None],
    lr: float = 0.01,
) -> float:
    """Adam on the squared error of g_phi(obs) to atanh(clip(directions)), full batch; the
    final mean squared error of tanh(g_phi) to the directions."""
    target = torch.atanh(directions.clamp(-TARGET_CLIP, TARGET_CLIP)).to(adversary.obs_shift.dtype)
    params = list(adversary.parameters())
    optimizer = torch.optim.Adam(params, lr=lr)
    for step in range(steps):
        with torch.enable_grad():
            loss = (pre_activation(adversary, obs) - target).square().mean()
            grads = torch.autograd.grad(loss, params)
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        optimizer.step()
        progress((step + 1) / steps)
    with torch.no_grad():
        return float((adversary.direction(obs) - directions.to(target.dtype)).square().mean())


__all__ = ["features", "fit_directions", "most_damaging_episode", "pre_activation"]
