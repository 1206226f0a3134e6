"""`harvest_core.allocation.buffers_kept`: what it asks of glibc, that it nests and restores, and
that inside it freed buffers really are reused (page faults counted in a fresh process)."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from harvest_core import allocation
from harvest_core.allocation import (
    GLIBC_START_THRESHOLD,
    KEPT_MMAP_THRESHOLD,
    KEPT_TRIM_THRESHOLD,
    M_MMAP_THRESHOLD,
    M_TRIM_THRESHOLD,
    _Keeper,
    buffers_kept,
)

ROOT = Path(__file__).resolve().parents[2]


class FakeLibc:
    def __init__(self, accepts: bool = True) -> None:
        self.calls: list[tuple[str, int, int] | tuple[str, int]] = []
        self.accepts = accepts

    def mallopt(self, param: int, value: int) -> int:
        self.calls.append(("mallopt", param, value))
        return 1 if self.accepts else 0

    def malloc_trim(self, pad: int) -> int:
        self.calls.append(("malloc_trim", pad))
        return 1


KEEP = [("mallopt", M_MMAP_THRESHOLD, KEPT_MMAP_THRESHOLD), ("mallopt", M_TRIM_THRESHOLD, KEPT_TRIM_THRESHOLD)]
RESTORE = [
    ("mallopt", M_MMAP_THRESHOLD, GLIBC_START_THRESHOLD),
    ("mallopt", M_TRIM_THRESHOLD, GLIBC_START_THRESHOLD),
    ("malloc_trim", 0),
]


def test_raises_the_thresholds_inside_and_trims_on_leaving() -> None:
    libc = FakeLibc()
    keeper = _Keeper(libc)
    with buffers_kept(keeper) as took:
        assert took is True
        assert libc.calls == KEEP
    assert libc.calls == KEEP + RESTORE
    assert keeper.inside == 0


def test_nested_and_concurrent_evaluations_set_it_once_and_the_last_restores() -> None:
    libc = FakeLibc()
    keeper = _Keeper(libc)
    with buffers_kept(keeper):
        with buffers_kept(keeper) as inner:
            assert inner is True
        assert libc.calls == KEEP  # the outer evaluation still runs: nothing restored yet
    assert libc.calls == KEEP + RESTORE


def test_restores_when_the_evaluation_raises() -> None:
    libc = FakeLibc()
    keeper = _Keeper(libc)
    with pytest.raises(RuntimeError), buffers_kept(keeper):
        raise RuntimeError("an evaluation error")
    assert libc.calls == KEEP + RESTORE
    assert keeper.inside == 0


def test_without_glibc_it_does_nothing_and_says_so() -> None:
    keeper = _Keeper(None)
    with buffers_kept(keeper) as took:
        assert took is False
    assert keeper.inside == 0


def test_a_refused_setting_is_reported_to_every_evaluation_inside() -> None:
    keeper = _Keeper(FakeLibc(accepts=False))
    with buffers_kept(keeper) as took, buffers_kept(keeper) as inner:
        assert took is False and inner is False


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the C library here is not glibc")
def test_glibc_is_found_and_takes_the_settings() -> None:
    assert allocation._KEEPER.libc is not None
    with buffers_kept() as took:
        assert took is True


# Forward passes of a 64x64 tanh MLP over 5000 rows, the evaluator's largest buffers (1.25 MiB
# activations): glibc, left to itself, keeps unmapping them and faulting them back in.
FAULTS = """
import json, resource, torch
from harvest_core.allocation import buffers_kept

torch.set_num_threads(1)
generator = torch.Generator().manual_seed(0)
net = torch.nn.Sequential(
    torch.nn.Linear(10, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, 6)
).requires_grad_(False)
x = torch.rand(5000, 10, generator=generator)

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        net(x)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults()
outside = faults()
with buffers_kept():
    faults()
    inside = faults()
faults()
print(json.dumps({"outside": outside, "inside": inside, "after": faults()}))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the C library here is not glibc")
def test_inside_freed_buffers_are_reused_instead_of_faulted_in_again() -> None:
    run = subprocess.run([sys.executable, "-c", FAULTS], cwd=ROOT, capture_output=True, text=True, check=True)
    counts = json.loads(run.stdout)
    # Outside: hundreds of pages faulted in again per pass; inside: none once warm. Page faults
    # count pages, not time: the figures do not depend on the machine's load.
    assert counts["outside"] > 20 * 100, counts
    assert counts["inside"] < counts["outside"] / 20, counts
    # After leaving, glibc's starting thresholds are back: freed buffers are given back again
    # (and faulted in again), as in a process that never entered.
    assert counts["after"] > 20 * 100, counts


def test_evaluate_as_a_library_leaves_the_allocator_alone_and_the_cli_opts_in(
    monkeypatch, tmp_path, moving_policy_file
) -> None:
    """`evaluate` called from someone's script sets nothing; `harvest evaluate` keeps the
    buffers for its run and restores glibc's starting values on leaving."""
    from harvest_cli.main import main
    from harvest_core import allocation
    from harvest_core.evaluation.evaluate import evaluate
    from harvest_core.policies.bundle import load_bundle
    from harvest_core.sim.scenario import load_scenario

    libc = FakeLibc()
    monkeypatch.setattr(allocation._KEEPER, "libc", libc)
    evaluate(load_scenario("preset:paper-4-targets"), load_bundle(moving_policy_file), episodes=1)
    assert libc.calls == []
    argv = ["evaluate", "--scenario", "preset:paper-4-targets", "--policy", str(moving_policy_file)]
    assert main([*argv, "--episodes", "1", "--quiet", "--out", str(tmp_path / "report.json")]) == 0
    assert libc.calls == KEEP + RESTORE
