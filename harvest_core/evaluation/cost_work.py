"""The units of work an evaluation does, counted exactly from its request (the cost model's
features; harvest_core.evaluation.cost prices them).

The evaluator's time is a sum of a few kinds of work, each costing about the same per unit
whatever the request: set-ups, batched steps (a round of torch dispatches, whatever the batch
size), attack iterations inside a step, elementwise work on observations, the channel over
every agent-target pair, the hidden units' activations and the multiply-adds of network
passes, and the certificate's bound propagation.

What the counts assume, and why:
- Every episode runs to max_steps (the most a job can cost: what admission control needs).
- A deterministic attack (none, learned, optimal) simulates one episode for all of them
  (harvest_core.evaluation.evaluate), so its condition costs nothing per episode.
- A pair costs the same at any batch size: the channel's compiled loop works in chunks of
  about 8,192 pairs (harvest_core.sim.channel_kernels), so a large batch does not spill out of
  the caches (field-10x60, 50 steps: 12.9 us a row-step from 100 to 4,000 rows, measured).
- An activation (tanh) is priced apart from the multiply-adds: one cost about as much as 135
  multiply-adds of a batched matrix product (clusters-16x64, 256 x 256, 200 episodes: 4.5 ns
  against 0.034 ns, measured), so a narrow network's passes are mostly its activations."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

from harvest_wire.report import NOMINAL

# A certificate's elementwise work per state and hidden unit: IBP's two bounds through the
# activation, and the relaxation's activations of its two ends and four candidate points,
# the arctanh and the sqrt of its slope's tangent point.
CERT_ACTIVATIONS = 10


@dataclass(frozen=True)
class Work:
    """Units of work, by kind (see the module's docstring)."""

    fixed: float = 0.0  # conditions, attack preparations and certificates: set-up of each
    step: float = 0.0  # batched simulator steps
    inner: float = 0.0  # iterations inside a step (attack gradient steps) and Adam steps
    obs: float = 0.0  # observation components touched, over every simulated row and step
    pair: float = 0.0  # agent-target pairs through the channel, over every row and step
    act: float = 0.0  # hidden units' activations of network passes (a backward pass counts as two)
    mac: float = 0.0  # multiply-adds of network passes (a backward pass counts as two)
    cert: float = 0.0  # multiply-adds of the certificate's back-substitution

    def __add__(self, other: Work) -> Work:
        return Work(*(a + b for a, b in zip(self.vector(), other.vector(), strict=True)))

    def __mul__(self, k: float) -> Work:
        return Work(*(a * k for a in self.vector()))

    __rmul__ = __mul__

    def vector(self) -> list[float]:
        return [getattr(self, f.name) for f in fields(self)]


FEATURES: tuple[str, ...] = tuple(f.name for f in fields(Work))


@dataclass(frozen=True)
class Network:
    """What the cost depends on in a policy: sizes only."""

    n_agents: int
    n_targets: int
    actor: Sequence[int]  # layer widths, input to output: [2M + T, *hidden, 2M] (5^M for lattice)
    critic: Sequence[int] | None = None
    head: str = "polar_clip"  # the manifest's action_head: a lattice head adds the argmax margin

    @property
    def obs_dim(self) -> int:
        return 2 * self.n_agents + self.n_targets

    @classmethod
    def of_bundle(cls, bundle: Any) -> Network:
        """From a harvest_core.policies.bundle.PolicyBundle (its manifest and its critic's shapes)."""
        m = bundle.manifest
        critic = [
            int(bundle.tensors[f"critic.{k}.weight"].shape[1])
            for k in range(64)
            if f"critic.{k}.weight" in bundle.tensors
        ]
        if critic:
            critic.append(1)
        return cls(m.n_agents, m.n_targets, [m.obs_dim, *m.hidden, m.output_dim], critic or None, m.action_head)


def macs(widths: Sequence[int] | None) -> float:
    """Multiply-adds of one forward pass of an MLP of these widths."""
    return 0.0 if not widths else float(sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=True)))


def activations(widths: Sequence[int] | None) -> float:
    """Activations of one forward pass of an MLP of these widths: its hidden units."""
    return 0.0 if not widths else float(sum(widths[1:-1]))


def passes(widths: Sequence[int] | None, n: float) -> Work:
    """`n` passes of one row through an MLP of these widths."""
    return Work(act=n * activations(widths), mac=n * macs(widths))


def cert_macs(widths: Sequence[int]) -> float:
    """CROWN back-substitution (harvest_core.verify.certify): for each layer m, 2 x its outputs rows
    through every layer below it."""
    layer = [a * b for a, b in zip(widths[:-1], widths[1:], strict=True)]
    return float(sum(2 * widths[m + 1] * sum(layer[:m]) for m in range(len(layer))) + sum(layer))


def rollout_work(rows: float, steps: int, net: Network, forwards: float, extra: Work | None = None) -> Work:
    """`rows` episodes for `steps` steps, `forwards` policy passes a row-step, and `extra` (other
    networks' passes) a row-step."""
    row_steps = rows * steps
    per_row_step = passes(net.actor, forwards) + (extra or Work())
    return (
        Work(step=steps, obs=row_steps * net.obs_dim, pair=row_steps * net.n_agents * net.n_targets)
        + row_steps * per_row_step
    )


def adversary_widths(net: Network, hidden: Sequence[int]) -> list[int]:
    return [net.obs_dim, *hidden, net.obs_dim]


def training_work(net: Network, steps: int, settings: Any) -> Work:
    """`learned`'s train_adversary: (iterations + 1) rollouts of rollout_episodes on mu_phi,
    the clean outputs of their states, and iterations x grad_steps Adam steps."""
    adv = adversary_widths(net, settings.hidden)
    rounds = settings.iterations + 1
    rollout = rollout_work(settings.rollout_episodes, steps, net, forwards=2.0, extra=passes(adv, 1))  # act + clean
    n = settings.grad_steps * settings.batch_size * 3
    adam = Work(inner=settings.grad_steps) + passes(adv, n) + passes(net.actor, n)
    return rounds * rollout + settings.iterations * adam + Work(fixed=1)


def preparation_work(name: str, net: Network, steps: int, settings: Any, epsilon: float) -> Work:
    """Training an adversary before its condition runs (nothing at epsilon 0: skipped)."""
    if epsilon == 0.0:
        return Work()
    if name == "learned":
        return training_work(net, steps, settings)
    if name == "optimal":
        return _optimal_preparation(net, steps, settings)
    return _disruption_preparation(name, net, steps, settings)


def _optimal_preparation(net: Network, steps: int, settings: Any) -> Work:
    from harvest_core.attacks import get_attack
    from harvest_core.attacks.learned import LearnedSettings

    adv = passes(adversary_widths(net, settings.hidden), 1)
    one = rollout_work(1, steps, net, forwards=1.0, extra=adv)
    work = Work(fixed=1)
    if settings.warm_start:
        warm = LearnedSettings(
            hidden=list(settings.hidden), activation=settings.activation, iterations=settings.warm_start_iterations
        )
        work += settings.restarts * (training_work(net, steps, warm) + one)
    for source in settings.distill_from:
        if source == "critic" and not net.critic:
            continue  # optimal skips critic for a bundle without one
        # distill.py: distill_episodes under the source attack (its default settings), then
        # distill_steps full-batch Adam steps of g_phi on that episode's states, then a flight.
        default = get_attack(source).settings_model()
        fit = Work(inner=settings.distill_steps) + (settings.distill_steps * steps * 3) * adv
        work += attack_rollout_work(source, net, steps, settings.distill_episodes, default) + fit + one
    population = 2 * ((settings.population + 1) // 2)
    return work + one + settings.generations * rollout_work(population, steps, net, forwards=1.0, extra=adv)


def _disruption_preparation(name: str, net: Network, steps: int, settings: Any) -> Work:
    """What a disruption (SPEC §6b) flies before its condition: failure the nominal episode (for
    N0), environment-worst its vertices (every one, or the local search's at most restarts x
    (1 + dims x max_rounds)), action-optimal its ES generations of candidates."""
    if name == "failure":
        return rollout_work(1, steps, net, forwards=1.0) + Work(fixed=1)
    if name == "environment-worst":
        dims = sum(1 if p == "height" else net.n_targets for p in settings.parameters)
        if 2**dims <= settings.max_vertices:
            return rollout_work(2**dims, steps, net, forwards=1.0) + Work(fixed=1)
        # The local search: its restarts, then rounds of every single flip of each (one batched
        # rollout of restarts x dims rows a round) until no flip improves. Priced at
        # search_rounds(dims) rounds, not max_rounds: see there.
        rounds = search_rounds(dims, settings.max_rounds)
        flips = rollout_work(settings.restarts * dims, steps, net, forwards=1.0)
        return rollout_work(settings.restarts, steps, net, forwards=1.0) + rounds * flips + Work(fixed=1)
    if name == "action-optimal":
        push = passes([net.obs_dim, settings.hidden, 2 * net.n_agents], 1)  # g_phi: one tanh layer
        population = 2 * ((settings.population + 1) // 2)
        one = rollout_work(1, steps, net, forwards=1.0, extra=push)
        return one + settings.generations * rollout_work(population, steps, net, forwards=1.0, extra=push)
    return Work()


def search_rounds(dims: int, max_rounds: int) -> int:
    """Rounds environment-worst's local search is priced at: half the coordinates of a random
    start are wrong on average, one improving flip a round, and one more round that finds none
    (a separable ECT's count; fewer are needed where flips interact favourably, more where they do
    not). The shipped paper-5 policies took 10 and 12 rounds at 15 dimensions
    (benchmarks/disruption_speed.py, "search")."""
    return min(max_rounds, math.ceil(dims / 2) + 1)


def condition_work(name: str, net: Network, steps: int, episodes: int, settings: Any) -> Work:
    """One condition's rollout (harvest_core.evaluation.evaluate.run_condition), preparation excluded."""
    from harvest_core.attacks import get_attack

    # failure: one episode per agent (SPEC §6b); a deterministic attack: one for all.
    rows = net.n_agents if name == "failure" else episodes if get_attack(name).stochastic else 1
    return attack_rollout_work(name, net, steps, rows, settings)


def attack_rollout_work(name: str, net: Network, steps: int, rows: int, settings: Any) -> Work:
    """`rows` episodes under attack `name` with `settings`: the passes of each step."""
    # The evaluator's own passes: the action, and for an attack the unperturbed action too
    # (action_shift); every row-step also touches the observation for the budget check.
    # A disruption (SPEC §6b) meters no action shift: one pass, as the nominal condition.
    forwards = 1.0 if name == NOMINAL or not certified(name) else 2.0
    work = rollout_work(rows, steps, net, forwards=forwards) + Work(fixed=1)
    k = getattr(settings, "steps", 0)
    if name == "pgd":
        # clean + start, then per iteration forward + backward (3) and the iterate's D (1).
        work += Work(inner=steps * k, obs=rows * steps * net.obs_dim * k) + passes(
            net.actor, rows * steps * (2 + 4 * k)
        )
    elif name == "critic":
        # next_value (policy, critic, the exact step's channel) for clean and start, then per
        # iteration forward + backward (3) and the iterate's value (1).
        # Each evaluation of next_value is a whole exact step (dozens of dispatches, and as many
        # again backward): an inner iteration per pass, not per ascent step as for pgd.
        n = 2 + 4 * k
        work += Work(
            inner=steps * n,
            obs=rows * steps * net.obs_dim * k,
            pair=rows * steps * net.n_agents * net.n_targets * n,
        )
        work += passes(net.actor, rows * steps * n) + passes(net.critic, rows * steps * n)
    return work


def certified(name: str) -> bool:
    """Only an observation attack's condition gets a certificate (a disruption has no ball)."""
    from harvest_core.attacks import get_attack

    return get_attack(name).target == "observation"


def certificate_work(net: Network, steps: int) -> Work:
    """One certificate over the nominal trajectory's states (at most max_steps of them)."""
    return Work(
        fixed=1,
        cert=steps * cert_macs(list(net.actor)),
        act=steps * CERT_ACTIVATIONS * activations(net.actor),
        mac=steps * macs(net.actor),
    )


def margin_work(net: Network, steps: int) -> Work:
    """A lattice head's certified argmax margin (harvest_core.verify.argmax): a bisection of
    MARGIN_ITERATIONS bound propagations over the nominal states, all states at once, each priced
    as a certificate's work (CROWN runs only on the moves IBP has not ruled out: at most the 5^M
    outputs the count uses); one set-up."""
    if net.head != "lattice":
        return Work()
    from harvest_core.verify.argmax import MARGIN_ITERATIONS

    one = certificate_work(net, steps)
    return MARGIN_ITERATIONS * one + Work(fixed=1 - MARGIN_ITERATIONS)
