"""Baselines and optimality gaps (SPEC v2 §4, §7, §8): a proved lower bound on the ECT
(`bounds`), an open-loop trajectory planner (`optimize`), the paper's A* on the lattice of
moves (`astar`) and Double DQN (`ddqn`). Every plan they return is re-scored by the exact
simulator (`harvest_core.sim.simulate`), so their numbers mean what an evaluation's numbers mean."""

# The longest search a planner is given, in CPU seconds (a day): `plan` refuses more, and the
# CLI's --time-limit and --reference-time-limit read this bound.
MAX_TIME_LIMIT = 86_400.0


def check_time_limit(seconds: float, what: str = "time_limit") -> None:
    """HarvestError (one line) unless 0 < seconds <= MAX_TIME_LIMIT."""
    from harvest_core.errors import HarvestError

    if not 0 < seconds <= MAX_TIME_LIMIT:
        raise HarvestError(f"{what} must be between 0 (excluded) and {MAX_TIME_LIMIT:.0f} CPU seconds, got {seconds:g}")
