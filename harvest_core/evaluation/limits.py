"""What one evaluation request may ask for in epsilons: one rule for the command line and the
service, so that a request the CLI runs is not a 422 on a server with default settings.

An epsilon above MAX_EPSILON (the observation is normalised to [0, 1] per component, so a
larger L-inf ball covers every observation) measures nothing an epsilon of 1 does not. A
server may lower or raise both through HARVEST_MAX_EPSILON and HARVEST_MAX_EPSILONS; the CLI
applies the defaults."""

from __future__ import annotations

from collections.abc import Sequence

from harvest_core.errors import EvaluationError

MAX_EPSILON = 1.0
MAX_EPSILONS = 16
# The shared list holds distances and fractions; a disruption whose epsilon counts whole steps
# (SPEC §6b `delay`) takes its own list, which this limit does not cover.
_WHOLE_STEPS = (
    "; a delay of whole steps takes its own list (attack_epsilons; on the CLI --attack-epsilons '{\"delay\": [2]}')"
)


def limit_problems(
    epsilons: Sequence[float], *, max_epsilon: float = MAX_EPSILON, max_epsilons: int = MAX_EPSILONS, whose: str = "the"
) -> list[tuple[tuple[str | int, ...], str]]:
    """(loc, message) for each epsilon-limit the request is over; `whose` names the limit's
    owner in the message ("this server's"). Empty when within."""
    problems: list[tuple[tuple[str | int, ...], str]] = []
    if len(epsilons) > max_epsilons:
        problems.append((("epsilons",), f"{len(epsilons)} epsilons is over {whose} limit of {max_epsilons}"))
    problems += [
        (("epsilons", i), f"{e:g} is over {whose} limit of {max_epsilon:g}{_WHOLE_STEPS}")
        for i, e in enumerate(epsilons)
        if e > max_epsilon
    ]
    return problems


def check_epsilon_limits(epsilons: Sequence[float]) -> None:
    """The default limits (the CLI's): EvaluationError naming the first epsilon over them."""
    problems = limit_problems(epsilons, whose="the default")
    if problems:
        loc, message = problems[0]
        raise EvaluationError(
            f"{'epsilons[' + str(loc[1]) + ']' if len(loc) > 1 else 'epsilons'}: {message}; observations are "
            "normalised to [0, 1], and a server applies the same limit (HARVEST_MAX_EPSILON)",
            loc=loc,
            type="limit_exceeded",
        )
