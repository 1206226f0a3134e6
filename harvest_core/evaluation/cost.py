"""What an evaluation will cost, in seconds of one CPU core, before it runs (issue 15).

The evaluator's time is a sum of a few kinds of work, each costing about the same per unit
whatever the request: batched steps (a round of torch dispatches, whatever the batch size),
attack iterations inside a step, elementwise work on observations, the channel over every
agent-target pair, multiply-adds of network passes, and the certificate's bound propagation.
`request_work` counts those units exactly from the request (conditions, episodes, max_steps,
agents, targets, the policy's layer sizes, every attack's settings, the radius and the
certificates it implies), in parts that a person can act on; `estimate` prices them with
coefficients measured on this machine by `benchmarks/cost_calibration.py`, which writes
`cost_coefficients.json` next to this file. A faster kernel changes the coefficients, not
this model: rerun that one command.

What it assumes, and why that is the right error to make:
- Every episode runs to max_steps. A policy that completes earlier is cheaper (the evaluator
  simulates only live episodes), so the estimate is the most the job can cost, which is what
  admission control needs; the ETA corrects itself from the job's progress.
- A deterministic attack (none, learned, optimal) simulates one episode for all of them
  (harvest_core.evaluation.evaluate), so its condition costs nothing per episode.
- The reference plan is priced at its CPU-time budget (DEFAULT_REFERENCE_TIME_LIMIT), the
  most it may take; nothing when it is already cached for the scenario.

Pure: no I/O but reading the coefficients file, no HTTP, no SQL."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

from harvest_core.errors import HarvestError
from harvest_wire.report import NOMINAL

COEFFICIENTS_PATH = Path(__file__).with_name("cost_coefficients.json")
CALIBRATE_COMMAND = "python benchmarks/cost_calibration.py"
SPILL_PAIRS = 4096  # batches of up to this many agent-target pairs stay in cache


@dataclass(frozen=True)
class Work:
    """Units of work, by kind (see the module's docstring)."""

    fixed: float = 0.0  # conditions, attack preparations and certificates: set-up of each
    step: float = 0.0  # batched simulator steps
    inner: float = 0.0  # iterations inside a step (attack gradient steps) and Adam steps
    obs: float = 0.0  # observation components touched, over every simulated row and step
    pair: float = 0.0  # agent-target pairs through the channel, over every row and step
    # The same pairs weighted by log2 of the batch's size over 4096 pairs: past the caches a
    # pair costs more (issue 15 measured 0.26 ms an episode at 4k episodes, 0.45 at 16k+).
    spill: float = 0.0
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


def _cert_macs(widths: Sequence[int]) -> float:
    """CROWN back-substitution (harvest_core.verify.certify): for each layer m, 2 x its outputs rows
    through every layer below it."""
    layer = [a * b for a, b in zip(widths[:-1], widths[1:], strict=True)]
    return float(sum(2 * widths[m + 1] * sum(layer[:m]) for m in range(len(layer))) + sum(layer))


def _rollout(rows: float, steps: int, net: Network, forwards: float, extra_macs: float = 0.0) -> Work:
    """`rows` episodes for `steps` steps, `forwards` policy passes a row-step."""
    row_steps = rows * steps
    pairs = net.n_agents * net.n_targets
    return Work(
        step=steps,
        obs=row_steps * net.obs_dim,
        pair=row_steps * pairs,
        spill=row_steps * pairs * max(0.0, math.log2(rows * pairs / SPILL_PAIRS)),
        mac=row_steps * (forwards * macs(net.actor) + extra_macs),
    )


def _adversary_widths(net: Network, hidden: Sequence[int]) -> list[int]:
    return [net.obs_dim, *hidden, net.obs_dim]


def _training(net: Network, steps: int, settings: Any) -> Work:
    """`learned`'s train_adversary: (iterations + 1) rollouts of rollout_episodes on mu_phi,
    the clean outputs of their states, and iterations x grad_steps Adam steps."""
    adv = macs(_adversary_widths(net, settings.hidden))
    rounds = settings.iterations + 1
    rollout = _rollout(settings.rollout_episodes, steps, net, forwards=2.0, extra_macs=adv)  # act + clean
    adam = Work(inner=settings.grad_steps, mac=settings.grad_steps * settings.batch_size * 3 * (adv + macs(net.actor)))
    return rounds * rollout + settings.iterations * adam + Work(fixed=1)


def _preparation(name: str, net: Network, steps: int, settings: Any, epsilon: float) -> Work:
    """Training an adversary before its condition runs (nothing at epsilon 0: skipped)."""
    if epsilon == 0.0:
        return Work()
    if name == "learned":
        return _training(net, steps, settings)
    if name == "optimal":
        from harvest_core.attacks.learned import LearnedSettings

        adv = macs(_adversary_widths(net, settings.hidden))
        one = _rollout(1, steps, net, forwards=1.0, extra_macs=adv)
        work = Work(fixed=1)
        if settings.warm_start:
            warm = LearnedSettings(
                hidden=list(settings.hidden), activation=settings.activation, iterations=settings.warm_start_iterations
            )
            work += settings.restarts * (_training(net, steps, warm) + one)
        from harvest_core.attacks import get_attack

        for source in settings.distill_from:
            if source == "critic" and not net.critic:
                continue  # optimal skips critic for a bundle without one
            # distill.py: distill_episodes under the source attack (its default settings), then
            # distill_steps full-batch Adam steps of g_phi on that episode's states, then a flight.
            default = get_attack(source).settings_model()
            fit = Work(inner=settings.distill_steps, mac=settings.distill_steps * steps * 3 * adv)
            work += _attack_rollout(source, net, steps, settings.distill_episodes, default) + fit + one
        population = 2 * ((settings.population + 1) // 2)
        return work + one + settings.generations * _rollout(population, steps, net, forwards=1.0, extra_macs=adv)
    return _disruption_preparation(name, net, steps, settings)


def _disruption_preparation(name: str, net: Network, steps: int, settings: Any) -> Work:
    """What a disruption (SPEC §6b) flies before its condition: failure the nominal episode (for
    N0), environment-worst its vertices (every one, or the local search's at most restarts x
    (1 + dims x max_rounds)), action-optimal its ES generations of candidates."""
    if name == "failure":
        return _rollout(1, steps, net, forwards=1.0) + Work(fixed=1)
    if name == "environment-worst":
        dims = sum(1 if p == "height" else net.n_targets for p in settings.parameters)
        if 2**dims <= settings.max_vertices:
            return _rollout(2**dims, steps, net, forwards=1.0) + Work(fixed=1)
        # The local search: its restarts, then rounds of every single flip of each (one batched
        # rollout of restarts x dims rows a round) until no flip improves. Priced at
        # search_rounds(dims) rounds, not max_rounds: see there.
        rounds = search_rounds(dims, settings.max_rounds)
        flips = _rollout(settings.restarts * dims, steps, net, forwards=1.0)
        return _rollout(settings.restarts, steps, net, forwards=1.0) + rounds * flips + Work(fixed=1)
    if name == "action-optimal":
        push = float(settings.hidden * (net.obs_dim + 2 * net.n_agents))
        population = 2 * ((settings.population + 1) // 2)
        one = _rollout(1, steps, net, forwards=1.0, extra_macs=push)
        return one + settings.generations * _rollout(population, steps, net, forwards=1.0, extra_macs=push)
    return Work()


def search_rounds(dims: int, max_rounds: int) -> int:
    """Rounds environment-worst's local search is priced at: half the coordinates of a random
    start are wrong on average, one improving flip a round, and one more round that finds none
    (a separable ECT's count; fewer are needed where flips interact favourably, more where they do
    not). The shipped paper-5 policies took 10 and 12 rounds at 15 dimensions
    (benchmarks/disruption_speed.py, "search")."""
    return min(max_rounds, math.ceil(dims / 2) + 1)


def condition_work(name: str, net: Network, steps: int, episodes: int, settings: Any) -> Work:
    """One condition's rollout (harvest_core.evaluation.evaluate._run_condition), preparation excluded."""
    from harvest_core.attacks import get_attack

    # failure: one episode per agent (SPEC §6b); a deterministic attack: one for all.
    rows = net.n_agents if name == "failure" else episodes if get_attack(name).stochastic else 1
    return _attack_rollout(name, net, steps, rows, settings)


def _attack_rollout(name: str, net: Network, steps: int, rows: int, settings: Any) -> Work:
    """`rows` episodes under attack `name` with `settings`: the passes of each step."""
    # The evaluator's own passes: the action, and for an attack the unperturbed action too
    # (action_shift); every row-step also touches the observation for the budget check.
    # A disruption (SPEC §6b) meters no action shift: one pass, as the nominal condition.
    forwards = 1.0 if name == NOMINAL or not _certified(name) else 2.0
    work = _rollout(rows, steps, net, forwards=forwards) + Work(fixed=1)
    k = getattr(settings, "steps", 0)
    if name == "pgd":
        # clean + start, then per iteration forward + backward (3) and the iterate's D (1).
        work += Work(
            inner=steps * k, obs=rows * steps * net.obs_dim * k, mac=rows * steps * macs(net.actor) * (2 + 4 * k)
        )
    elif name == "critic":
        # next_value (policy, critic, the exact step's channel) for clean and start, then per
        # iteration forward + backward (3) and the iterate's value (1).
        # Each evaluation of next_value is a whole exact step (dozens of dispatches, and as many
        # again backward): an inner iteration per pass, not per ascent step as for pgd.
        passes = 2 + 4 * k
        work += Work(
            inner=steps * passes,
            obs=rows * steps * net.obs_dim * k,
            pair=rows * steps * net.n_agents * net.n_targets * passes,
            mac=rows * steps * (macs(net.actor) + macs(net.critic)) * passes,
        )
    return work


def _certified(name: str) -> bool:
    """Only an observation attack's condition gets a certificate (a disruption has no ball)."""
    from harvest_core.attacks import get_attack

    return get_attack(name).target == "observation"


def certificate_work(net: Network, steps: int) -> Work:
    """One certificate over the nominal trajectory's states (at most max_steps of them)."""
    return Work(fixed=1, cert=steps * _cert_macs(list(net.actor)), mac=steps * macs(net.actor))


def margin_work(net: Network, steps: int) -> Work:
    """A lattice head's certified argmax margin (harvest_core.verify.argmax): a bisection of
    MARGIN_ITERATIONS bound propagations over the nominal states, all states at once, each priced
    as a certificate's multiply-adds (CROWN runs only on the moves IBP has not ruled out: at
    most the 5^M outputs the count uses); one set-up."""
    if net.head != "lattice":
        return Work()
    from harvest_core.verify.argmax import MARGIN_ITERATIONS

    one = certificate_work(net, steps)
    return Work(fixed=1, cert=MARGIN_ITERATIONS * one.cert, mac=MARGIN_ITERATIONS * one.mac)


@dataclass(frozen=True)
class Coefficients:
    """Seconds per unit of each kind of work, and where they were measured."""

    seconds: dict[str, float]
    calibration: dict[str, Any] = field(default_factory=dict)

    def price(self, work: Work) -> float:
        return sum(self.seconds.get(name, 0.0) * units for name, units in zip(FEATURES, work.vector(), strict=True))


@lru_cache(maxsize=4)
def load_coefficients(path: Path = COEFFICIENTS_PATH) -> Coefficients:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        seconds = {name: float(data["seconds_per_unit"][name]) for name in FEATURES}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise HarvestError(f"cost coefficients {path} unreadable ({exc}); recalibrate: {CALIBRATE_COMMAND}") from None
    if not all(math.isfinite(v) and v >= 0 for v in seconds.values()):
        raise HarvestError(f"cost coefficients {path} must be finite and >= 0; recalibrate: {CALIBRATE_COMMAND}")
    return Coefficients(seconds, data.get("calibration", {}))


@dataclass(frozen=True)
class Part:
    """One share of an evaluation's cost, named for what would reduce it."""

    name: str  # conditions | attack training | certificates | radius | reference
    field: list[str | int]  # the request field that drives it (for a 422 that names it)
    advice: str
    work: Work = field(default_factory=Work)
    seconds: float = 0.0  # fixed seconds on top of the priced work (the reference plan)


@dataclass(frozen=True)
class Estimate:
    seconds: float
    parts: dict[str, float]  # seconds by part name

    @property
    def largest(self) -> str:
        return max(self.parts, key=self.parts.__getitem__)


def request_work(
    scenario: Any,
    request: Any,
    net: Network,
    episodes: int,
    *,
    reference: bool = False,
    reference_cached: bool = False,
    gate_max_shift: float | None = None,
) -> list[Part]:
    """The parts of an evaluation's cost. `request` is a harvest_core.evaluation.evaluate.CheckedRequest
    (its conditions, parsed attack settings and radius); `scenario` a Scenario."""
    from harvest_core.evaluation.radius import expected_probes
    from harvest_core.planning.gap import DEFAULT_REFERENCE_TIME_LIMIT

    steps = scenario.max_steps
    conditions, training, certificates = Work(), Work(), Work()
    attacked_epsilons: set[float] = set()
    for spec in request.conditions:
        settings = request.settings.get(spec.attack)
        conditions += condition_work(spec.attack, net, steps, episodes, settings)
        training += _preparation(spec.attack, net, steps, settings, spec.epsilon)
        if not spec.is_nominal and _certified(spec.attack):
            attacked_epsilons.add(spec.epsilon)
    # One certificate per distinct epsilon of an attacked condition (evaluate's `certify`), and
    # a lattice head's argmax margin once there is a nominal trajectory (always).
    certificates += len(attacked_epsilons) * certificate_work(net, steps) + margin_work(net, steps)
    parts = [
        Part("conditions", ["body", "episodes"], "ask for fewer episodes, attacks or epsilons", conditions),
        Part(
            "attack training",
            ["body", "attack_settings"],
            "train the learned/optimal adversaries less (iterations, generations, population, restarts) or drop them",
            training,
        ),
        Part("certificates", ["body", "epsilons"], "ask for fewer epsilons", certificates),
    ]
    spec = request.radius
    if spec is not None:
        probes = expected_probes(spec)
        settings = request.settings.get(spec.attack)
        # Each probe: one condition at a new epsilon (with its preparation and certificate).
        probe = condition_work(spec.attack, net, steps, episodes, settings) + _preparation(
            spec.attack, net, steps, settings, spec.max_epsilon
        )
        if _certified(spec.attack):
            probe += certificate_work(net, steps)
        work = probes * probe
        shift = spec.max_shift if spec.max_shift is not None else gate_max_shift
        if shift is not None and _certified(spec.attack):
            work += probes * certificate_work(net, steps)  # the certified radius's bisection
        parts.append(
            Part(
                "radius", ["body", "radius"], "widen radius.tolerance or lower radius.max_epsilon (fewer probes)", work
            )
        )
    if reference and not reference_cached:
        parts.append(
            Part(
                "reference",
                ["body", "reference"],
                "ask without the reference (planned once per scenario, then cached)",
                seconds=DEFAULT_REFERENCE_TIME_LIMIT,
            )
        )
    return parts


def estimate(parts: Iterable[Part], coefficients: Coefficients | None = None) -> Estimate:
    coefficients = coefficients or load_coefficients()
    priced = {p.name: coefficients.price(p.work) + p.seconds for p in parts}
    return Estimate(sum(priced.values()), priced)


def estimate_request(
    scenario: Any, request: Any, bundle: Any, episodes: int, *, reference: bool = False, reference_cached: bool = False
) -> tuple[Estimate, list[Part]]:
    """The estimate of a checked request (harvest_core.evaluation.request.CheckedRequest) for a
    policy bundle, and its parts: the one estimate path, which the service's submission and
    `harvest evaluate --estimate` both take. `reference_cached`: the reference plan is known
    already (it then costs nothing)."""
    shift = request.gate.max_certified_action_shift if request.gate is not None else None
    parts = request_work(
        scenario,
        request,
        Network.of_bundle(bundle),
        episodes,
        reference=reference,
        reference_cached=reference_cached,
        gate_max_shift=shift,
    )
    return estimate(parts), parts


def eta_seconds(estimated: float | None, progress: float, elapsed: float | None) -> float | None:
    """Seconds still to run: from the rate of progress so far once there is some, else the
    estimate minus the time already spent (never below 0); None before the job starts
    without an estimate, or once there is nothing left."""
    if elapsed is None:  # queued: all of it is still to run
        return estimated
    if progress >= 1.0:
        return 0.0
    if progress > 0.0:
        return max(0.0, elapsed * (1.0 - progress) / progress)
    return None if estimated is None else max(0.0, estimated - elapsed)


def describe(estimate_: Estimate, limit: float, parts: Sequence[Part]) -> tuple[str, list[str | int]]:
    """The 422's detail and the field to name: the estimate, its parts, what to reduce."""
    shares = ", ".join(
        f"{name} {s:.3g} s" for name, s in sorted(estimate_.parts.items(), key=lambda kv: -kv[1]) if s > 0
    )
    top = next(p for p in parts if p.name == estimate_.largest)
    msg = (
        f"estimated {estimate_.seconds:.3g} s of CPU ({shares}), over this server's limit of {limit:.3g} s; "
        f"most of it is {top.name}: {top.advice}"
    )
    return msg, top.field
