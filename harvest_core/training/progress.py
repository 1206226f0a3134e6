"""The progress line `harvest train` prints every log_every updates."""

from __future__ import annotations

import math

__all__ = ["duration", "progress_line"]


def duration(seconds: float) -> str:
    """Whole seconds as 'MmSSs', or 'HhMMm' from an hour on.

    >>> duration(75.4), duration(3725)
    ('1m15s', '1h02m')
    """
    seconds = max(0, round(seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def progress_line(
    *,
    update: int,
    total: int,
    env_steps: int,
    wall: float,
    train_ect: float,
    train_return: float,
    done_rate: float,
    eval_ect: float,
    best: float,
    disrupted: float | None,
) -> str:
    """One log line. Numbers not measured yet are '-' rather than nan/inf (the nominal ECT is
    evaluated every eval_every updates, episode statistics exist once an episode has ended);
    the ETA extrapolates the mean wall time per update so far. disrupted: the disrupted
    evaluation set's mean ECT, None for a run without --disrupt (no column).

    >>> progress_line(update=1, total=2, env_steps=4096, wall=2.0, train_ect=math.nan, train_return=math.nan,
    ...               done_rate=math.nan, eval_ect=math.nan, best=math.inf, disrupted=None)
    'update 1/2 steps 4096 (2048 steps/s, 0m02s elapsed, eta 0m02s) train ECT - return - done - nominal ECT - best -'
    """

    def num(value: float, fmt: str) -> str:
        return format(value, fmt) if math.isfinite(value) else "-"

    eta = wall / update * (total - update) if update else math.nan
    return (
        f"update {update}/{total} steps {env_steps} ({env_steps / wall:.0f} steps/s, "
        f"{duration(wall)} elapsed, eta {duration(eta) if math.isfinite(eta) else '-'}) "
        f"train ECT {num(train_ect, '.2f')} return {num(train_return, '.1f')} done {num(done_rate, '.0%')} "
        f"nominal ECT {num(eval_ect, '.3f')}"
        + ("" if disrupted is None else f" disrupted ECT {num(disrupted, '.3f')}")
        + f" best {num(best, '.3f')}"
    )
