"""PPO for the batched harvesting env (paper Sec. III-A), in the spirit of CleanRL's
ppo_continuous_action.py: Gaussian policy on the network's mean output with a
state-independent log std, orthogonal init, Adam with a linearly annealed learning rate,
advantage normalisation per minibatch, clipped policy and value losses, global grad-norm
clipping, fixed reward scaling; optionally the SR²L smoothing regulariser.

Randomness comes from one explicit torch.Generator seeded in `seeded_generators` (never the
global RNG), so a run is bit-identical for a seed on the same machine and thread count.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.accounting import travel_time
from harvest_core.sim.disruption import agents_running
from harvest_core.sim.env import EnvState
from harvest_core.sim.rollout import run_autoreset
from harvest_core.sim.scenario import Scenario
from harvest_core.training.checkpoint import load_checkpoint, save_checkpoint
from harvest_core.training.config import PPOConfig
from harvest_core.training.disrupted import observation_noise
from harvest_core.training.disruption_mixture import RowDisruptions
from harvest_core.training.gae import gae
from harvest_core.training.losses import (
    gaussian_entropy,
    gaussian_log_prob,
    normalize_advantages,
    policy_loss,
    rho_bound_loss,
    value_loss,
)
from harvest_core.training.networks import make_network, nominal_ect, nominal_episode
from harvest_core.training.privileged_critic import hidden_features
from harvest_core.training.progress import progress_line
from harvest_core.training.rewards import data_left_norm, step_rewards
from harvest_core.training.run_state import RunState
from harvest_core.training.smoothing import adversary_update, smoothing_loss

__all__ = ["PPOConfig", "TrainResult", "collect_rollout", "make_network", "nominal_ect", "train"]


@dataclass
class TrainResult:
    net: PolicyNetwork  # float32; the best-evaluated parameters when keep_best
    nominal_ect: float  # deterministic nominal ECT of `net`
    final_ect: float  # of the last parameters
    curve: list[dict[str, float]]
    env_steps: int
    wall_s: float

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.wall_s if self.wall_s > 0 else math.nan


def collect_rollout(run: RunState) -> dict[str, Tensor]:
    """num_envs x rollout_steps transitions with sampled actions; episodes restart as they end."""
    cfg, env, net = run.cfg, run.env, run.net
    st = env.tensors
    s, e = cfg.rollout_steps, cfg.num_envs
    keys = ("obs", "act", "logp", "val", "next_val", "rew", "term", "ended")
    critic = run.critic
    buf: dict[str, list[Tensor]] = {k: [] for k in keys + (("true_obs", "features") if critic else ())}
    shown: list[RowDisruptions] = []  # the rows' disruptions when they acted (before any restart)
    agents = run.scenario.n_agents
    assert net.log_std is not None
    std = net.log_std.detach().exp()

    disrupted = run.disrupted

    def act(seen: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        # What the controller receives: the env's view (delay, dropout) and the `uniform` noise.
        if disrupted is not None and disrupted.rows is not None:
            seen = observation_noise(seen, disrupted.rows.obs_noise, run.gen)
            shown.append(disrupted.rows)
        obs32 = seen.to(torch.float32)
        mean = net.mean_output(obs32)
        sample = mean + std * torch.randn(mean.shape, generator=run.gen)
        for k, v in (
            ("obs", obs32),
            ("act", sample),
            ("logp", gaussian_log_prob(sample, mean, net.log_std)),
        ):
            buf[k].append(v)
        return polar_action(sample, cfg.action_head, env.rho_max)

    def restart(state: EnvState, rows: Tensor) -> EnvState:
        assert disrupted is not None
        return disrupted.restart(env, state, rows, run.gen)

    state = run.state
    with torch.no_grad():
        for tr in run_autoreset(env, act, run.state, s, run.gen, on_reset=None if disrupted is None else restart):
            res, state = tr.result, tr.state
            # The critic judges the true state (an asymmetric critic: it is not the policy, and a
            # delayed row's value depends on where the agents are, not on what they were shown).
            ended = res.terminated | res.truncated
            nxt = res.state  # before the reset: where the ended episodes ended
            true_obs, next_obs = tr.obs.to(torch.float32), env.observe(nxt).to(torch.float32)
            if critic is None:
                buf["val"].append(net.value(true_obs))
                buf["next_val"].append(net.value(next_obs))
            else:
                features = hidden_features(shown[-1], nxt.steps - 1, agents)
                buf["val"].append(critic(true_obs, features))
                buf["next_val"].append(critic(next_obs, hidden_features(shown[-1], nxt.steps, agents)))
                buf["true_obs"].append(true_obs)
                buf["features"].append(features)
            # In the row's own world: its data, and its stopped agents out of travel (SPEC §6b).
            d = nxt.disruption
            running = None if d is None else agents_running(d, nxt.steps)
            travel = travel_time(nxt.positions, st.finals, env.rho_max, running)
            left = data_left_norm(st.data if d is None else d.data, nxt.collected)
            raw = step_rewards(cfg.penalty, res.moved, ended, nxt.done, travel, left)
            rew = raw * cfg.reward_scale
            run.ep_return += raw
            if bool(ended.any()):
                out = env.outcome(nxt)
                for i in ended.nonzero().flatten().tolist():
                    run.recent.append((float(out.ect[i]), bool(out.completed[i]), float(run.ep_return[i])))
                run.ep_return = torch.where(ended, 0.0, run.ep_return)
            term = ended if not cfg.bootstrap_truncated else res.terminated
            for k, v in (
                ("rew", rew.to(torch.float32)),
                ("term", term),
                ("ended", ended),
            ):
                buf[k].append(v)
    run.state = state
    run.env_steps += s * e
    return {k: torch.stack(v) for k, v in buf.items()}


def _update(run: RunState, roll: dict[str, Tensor], lr: float) -> dict[str, float]:
    cfg, net = run.cfg, run.net
    adv, ret = gae(roll["rew"], roll["val"], roll["next_val"], roll["term"], roll["ended"], cfg.gamma, cfg.gae_lambda)
    n = cfg.batch_size
    b = {
        "obs": roll["obs"].reshape(n, -1),
        "act": roll["act"].reshape(n, -1),
        "logp": roll["logp"].reshape(n),
        "val": roll["val"].reshape(n),
        "adv": adv.reshape(n),
        "ret": ret.reshape(n),
    }
    critic, critic_opt = run.critic, run.critic_opt
    if critic is not None:
        b["true_obs"] = roll["true_obs"].reshape(n, -1)
        b["features"] = roll["features"].reshape(n, -1)
    for group in [*run.opt.param_groups, *(critic_opt.param_groups if critic_opt is not None else [])]:
        group["lr"] = lr
    mb = n // cfg.num_minibatches
    stats: dict[str, list[float]] = {
        k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac", "smooth_div", "rho_bound")
    }
    if critic is not None:
        stats["bundle_value_loss"] = []  # the bundle's critic; value_loss is the privileged one's
    assert net.log_std is not None
    for _ in range(cfg.update_epochs):
        perm = torch.randperm(n, generator=run.gen)
        for start in range(0, n - mb + 1, mb):
            idx = perm[start : start + mb]
            obs = b["obs"][idx]
            mean = net.mean_output(obs)
            new_logp = gaussian_log_prob(b["act"][idx], mean, net.log_std)
            mb_adv = normalize_advantages(b["adv"][idx]) if cfg.norm_adv else b["adv"][idx]
            pg, kl, clip_frac = policy_loss(new_logp, b["logp"][idx], mb_adv, cfg.clip_coef)
            clip = cfg.clip_coef if cfg.clip_vloss else None
            if critic is None:
                v_loss = value_loss(net.value(obs), b["val"][idx], b["ret"][idx], clip)
                critics_loss = v_loss
            else:
                # The advantages are the privileged critic's; the bundle's critic still learns
                # the values, of the true observation, so that a later fine-tune starts from them.
                true_obs = b["true_obs"][idx]
                v_loss = value_loss(critic(true_obs, b["features"][idx]), b["val"][idx], b["ret"][idx], clip)
                bundle_v_loss = value_loss(net.value(true_obs), b["val"][idx], b["ret"][idx], None)
                critics_loss = v_loss + bundle_v_loss
                stats["bundle_value_loss"].append(float(bundle_v_loss.detach()))
            entropy = gaussian_entropy(net.log_std)
            loss = pg - cfg.ent_coef * entropy + cfg.vf_coef * critics_loss
            if cfg.rho_bound_coef and cfg.action_head == "polar_clip":
                bound = rho_bound_loss(mean, run.env.rho_max)
                loss = loss + cfg.rho_bound_coef * bound
                stats["rho_bound"].append(float(bound.detach()))
            if run.adv is not None and run.adv_opt is not None and cfg.smooth is not None:
                adversary_update(run.adv, run.adv_opt, net, obs, run.env.rho_max, cfg.smooth.adversary_steps)
                reg = smoothing_loss(run.adv, net, obs, run.env.rho_max)
                loss = loss + cfg.smooth.coef * reg
                stats["smooth_div"].append(float(reg.detach()))
            run.opt.zero_grad(set_to_none=True)
            if critic_opt is not None:
                critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            run.opt.step()
            if critic is not None and critic_opt is not None:  # made together (RunState)
                torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.max_grad_norm)
                critic_opt.step()
            for k, v in (
                ("policy_loss", pg),
                ("value_loss", v_loss),
                ("entropy", entropy),
                ("approx_kl", kl),
                ("clip_frac", clip_frac),
            ):
                stats[k].append(float(v.detach()))
    return {k: (sum(v) / len(v) if v else math.nan) for k, v in stats.items()}


def _evaluate(run: RunState) -> tuple[float, dict[str, float]]:
    """Nominal ECT and, with --disrupt, the disrupted evaluation set's figures and the score
    they make (eval_score); records whether the nominal ECT is under the keep_best cap."""
    ect, steps = nominal_episode(run.scenario, run.net)
    extra, eligible = {}, True
    if run.disrupted is not None:
        cap = run.disrupted.cfg.best_nominal_max
        eligible = cap is None or ect <= cap
        run.disrupted.nominal_steps = steps  # N0 of the failure components follows the policy
        extra = run.disrupted.evaluate(run.net)
        share = run.disrupted.cfg.nominal_share
        extra["eval_score"] = share * ect + (1 - share) * extra["eval_disrupted_ect"]
        if run.disrupted.cfg.nominal_share_step:
            extra["nominal_share"] = run.disrupted.adapt_nominal_share(ect)
    run.last_eligible = eligible
    return ect, extra


def _keep_if_best(run: RunState, ect: float, extra: dict[str, float]) -> float:
    """The update's score (config: keep_best, DisruptionConfig.best_worst_weight), and its
    parameters kept when the score is the lowest so far under the cap. With a worst-case
    weight only the updates that ran an adversarial search have a score (nan otherwise); with
    worst-case bars (best_worst_max) only those whose search met every bar are candidates."""
    score = extra.get("eval_score", ect)
    d = run.cfg.disrupt
    weight = d.best_worst_weight if d is not None else 0.0
    searched = any(key.startswith("worst_") for key in extra)
    if weight:
        if not searched:
            return math.nan
        score = (1 - weight) * score + weight * max(v for k, v in extra.items() if k.startswith("worst_"))
        extra["eval_score"] = score
    if d is not None and d.best_worst_max:
        # The worst cases' bars: an update is a candidate only where its search met every one.
        bounds = d.worst_bounds
        run.last_eligible = (
            run.last_eligible
            and searched
            and all(extra[f"worst_{key}"] <= ratio * ect for key, ratio in bounds.items())
        )
        extra["eval_eligible"] = float(run.last_eligible)
    if run.last_eligible and score < run.best_ect:
        run.best_ect = score
        run.best_params = copy.deepcopy(run.net.state_dict())
    return score


def _evaluate_and_search(run: RunState, evaluate: bool, search: bool) -> tuple[float, dict[str, float], float]:
    """This update's evaluation (nan when not due), adversarial search, and keep_best's score."""
    ect, extra = _evaluate(run) if evaluate else (math.nan, {})
    if search:
        assert run.disrupted is not None
        extra = {**extra, **run.disrupted.search(run.net)}
    return ect, extra, (_keep_if_best(run, ect, extra) if evaluate else math.nan)


Logger = Callable[[str], None]


def train(
    scenario: Scenario,
    cfg: PPOConfig,
    *,
    resume: Path | None = None,
    checkpoint: Path | None = None,
    log: Logger | None = None,
    stop_after: int | None = None,
) -> TrainResult:
    """Train (or continue, from `resume`) to cfg.total_steps; checkpoints every
    cfg.checkpoint_every updates and at the end when `checkpoint` is given. `stop_after`
    interrupts the run after that many updates in all (the schedule stays the full run's),
    checkpointing there, so that a later `resume` continues it bit for bit."""
    run = RunState(scenario, cfg)
    if resume is not None:
        run.restore(load_checkpoint(resume))
    total = cfg.num_updates
    final_ect = final_score = math.nan
    every = cfg.disrupt.adversarial_every if cfg.disrupt is not None else 0
    # Whether keep_best needs the last update's search (its score or its candidacy uses it).
    searches_last = cfg.disrupt is not None and (cfg.disrupt.best_worst_weight > 0 or bool(cfg.disrupt.best_worst_max))
    while run.update < total:
        if stop_after is not None and run.update >= stop_after:
            if checkpoint is not None:
                save_checkpoint(checkpoint, run.payload())
            break
        t0 = time.perf_counter()
        frac = run.update / total
        lr = cfg.lr * (1.0 - frac) if cfg.anneal_lr else cfg.lr
        if cfg.log_std_final is not None:
            assert run.net.log_std is not None
            with torch.no_grad():
                run.net.log_std.fill_(cfg.init_log_std + frac * (cfg.log_std_final - cfg.init_log_std))
                if cfg.action_head == "polar_clip":
                    run.net.log_std[0::2] += cfg.rho_log_std_offset
        roll = collect_rollout(run)
        stats = _update(run, roll, lr)
        run.update += 1
        is_last = run.update == total
        # The last update searches only when keep_best's score or candidacy needs the worst case.
        search = every > 0 and ((run.update % every == 0 and not is_last) or (is_last and searches_last))
        eval_ect, extra, score = _evaluate_and_search(run, run.update % cfg.eval_every == 0 or is_last, search)
        if is_last:
            final_ect, final_score = eval_ect, score
        dt = time.perf_counter() - t0
        run.wall += dt
        recent = list(run.recent)
        train_ect = sum(r[0] for r in recent) / len(recent) if recent else math.nan
        done_rate = sum(r[1] for r in recent) / len(recent) if recent else math.nan
        train_return = sum(r[2] for r in recent) / len(recent) if recent else math.nan
        run.curve.append(
            {
                "update": run.update,
                "env_steps": run.env_steps,
                "wall_s": run.wall,
                "steps_per_s": cfg.batch_size / dt,
                "train_ect": train_ect,
                "train_completion": done_rate,
                "train_return": train_return,
                "eval_ect": eval_ect,
                "lr": lr,
                **stats,
                **extra,
            }
        )
        if log is not None and (run.update % cfg.log_every == 0 or is_last or run.update == 1):
            disrupted = extra.get("eval_disrupted_ect", math.nan)
            line = progress_line(
                update=run.update,
                total=total,
                env_steps=run.env_steps,
                wall=run.wall,
                train_ect=train_ect,
                train_return=train_return,
                done_rate=done_rate,
                eval_ect=eval_ect,
                best=run.best_ect,
                disrupted=None if run.disrupted is None else disrupted,
            )
            log(line)
        if checkpoint is not None and (run.update % cfg.checkpoint_every == 0 or is_last):
            save_checkpoint(checkpoint, run.payload())
    if math.isnan(final_ect):  # resumed from a finished run: nothing trained, evaluate as is
        final_ect, _, final_score = _evaluate_and_search(run, True, searches_last)
    better = run.best_ect < final_score or not run.last_eligible
    kept = cfg.keep_best and run.best_params is not None and better
    if kept:
        assert run.best_params is not None
        run.net.load_state_dict(run.best_params)
    return TrainResult(
        run.net,
        nominal_ect(scenario, run.net) if kept else final_ect,
        final_ect,
        run.curve,
        run.env_steps,
        run.wall,
    )
