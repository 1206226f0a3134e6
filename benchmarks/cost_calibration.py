"""Calibrate the cost model (harvest_core.evaluation.cost) on this machine, and check it on every
calibration request and on held-out ones, all measured in one run.

    .venv/bin/python benchmarks/cost_calibration.py --check-only          # check the shipped coefficients
    .venv/bin/python benchmarks/cost_calibration.py --out "$TMPDIR/c.json"  # measure, fit, check the fit
    .venv/bin/python benchmarks/cost_calibration.py --out harvest_core/evaluation/cost_coefficients.json

1. Measure: `evaluate` on the calibration requests (CALIBRATION: every kind of work the model
   counts; every attack and disruption of the registry; learned and optimal on large scenarios;
   a lattice head) and the held-out ones (CHECK: other scenarios, sizes and settings, none of
   them in the fit). CPU time of this process (time.process_time), one torch thread and one
   BLAS thread (as a worker runs), each run after a gc.collect() (the request before pays for
   its own garbage, not this one). The requests run in rounds, each request once a round,
   --repeats rounds; each request's figure is the median of its rounds, so a change in the
   machine's load during the run falls on every request alike rather than on the few that ran
   then. A probe request (PROBE) runs every round too: its median against the one recorded at
   the fit says how much slower this machine is now than then (printed; --normalise divides
   the measured times by it).
2. Fit (unless --check-only): seconds per unit >= 0 by non-negative least squares on relative
   errors, over the calibration requests; writes them with the probe's figure to --out (the
   shipped file only when asked: harvest_core/evaluation/cost_coefficients.json).
3. Check: estimate / CPU for every request, calibration and held-out; exit 1 when any is
   outside 1 +- --tolerance (0.3), naming it; a request under --floor (FLOOR_S, 0.2) CPU
   seconds is off only when its estimate is more than tolerance x floor (0.06 s) from it.

Random policies of each scenario's shape, on the scenario with DATA_SCALE times each target's
data: no target completes, so every episode runs to max_steps with every agent-target pair
still needed, the case the estimate prices (its upper bound). With the presets' own data a
random policy completes targets on long episodes and the channel skips their pairs: on
field-10x60 at its 350 steps, 46 % of the pairs were still needed, and uniform at 500 episodes
took 2.24-2.28 s of CPU against 2.74-2.83 s with no target complete (20:36 UTC, load 2.6;
estimate 2.70 s). Not priced, so not here: `certify_ect` (its
reachability splits and bisects as far as the proof gets: 15 to 51 s of CPU on paper-4 for
the same request shape, measured; docs/benchmarks.md). After a change to the evaluator's
speed, rerun the last command and commit the file.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

Case = dict[str, Any]
COMMAND = "python benchmarks/cost_calibration.py"
DATA_SCALE = 1000.0
# Below this many CPU seconds a request is judged on absolute error, tolerance x FLOOR_S: the
# machine's own noise is that large there. paper-4-targets failure 0.3 (100 steps, three
# rollouts of 1-3 rows) took 0.136-0.244 s in eight runs in one process (21:03 UTC, load 3.3),
# and its median of 3 rounds 0.128-0.174 s in four processes, with the same estimate (0.184 s).
FLOOR_S = 0.2


def _case(
    scenario: str,
    steps: int | None,
    episodes: int,
    attacks: tuple[str, ...] = (),
    epsilons: tuple[float, ...] = (),
    settings: dict[str, Any] | None = None,
    hidden: tuple[int, ...] = (64, 64),
    critic: bool = False,
    head: str = "polar_clip",
    own: dict[str, list[float]] | None = None,
) -> Case:
    """A request: `own` gives attacks their own epsilons (a delay counts steps)."""
    return {
        "scenario": scenario,
        "steps": steps,
        "episodes": episodes,
        "attacks": list(attacks) + list(own or {}),
        "epsilons": list(epsilons),
        "attack_epsilons": own,
        "settings": settings,
        "hidden": list(hidden),
        "critic": critic,
        "head": head,
    }


SMALL, P5, FIELD, CLUSTERS = "paper-4-targets", "paper-5-targets", "field-10x60", "clusters-16x64"
OPTIMAL_SMALL = {"optimal": {"generations": 10, "restarts": 1, "warm_start_iterations": 1}}
CALIBRATION: list[Case] = [
    _case(SMALL, 100, 100),
    _case(SMALL, 100, 2000, ("uniform",), (0.05,)),
    _case(SMALL, 100, 400, ("uniform",), (0.02, 0.05, 0.1, 0.2)),
    _case(P5, 100, 4000, ("uniform",), (0.05,), hidden=(16,)),
    _case(SMALL, 100, 200, ("pgd",), (0.05,), {"pgd": {"steps": 5}}),
    _case(SMALL, 60, 100, ("critic",), (0.05,), {"critic": {"steps": 3}}, critic=True),
    _case(SMALL, 100, 10, ("learned",), (0.05,), {"learned": {"iterations": 2}}),
    _case(SMALL, 60, 10, ("optimal",), (0.05,), OPTIMAL_SMALL),
    _case(FIELD, 60, 300, ("uniform",), (0.05,)),
    _case(FIELD, 20, 1000, ("uniform",), (0.05,)),
    _case(FIELD, 40, 100, ("pgd",), (0.05,)),
    _case(FIELD, 60, 10, ("learned",), (0.05,), {"learned": {"iterations": 1}}),
    _case(FIELD, 120, 10, ("optimal",), (0.05,), {"optimal": {"generations": 4, "restarts": 1}}),
    _case(CLUSTERS, 50, 200, ("uniform",), (0.05,), hidden=(256, 256)),
    _case(CLUSTERS, 50, 1),
    # Long episodes of a few rows on a large network: per-step overheads, not per-pair work.
    _case(CLUSTERS, 200, 8, ("learned",), (0.05,), {"learned": {"iterations": 1}}),
    _case("family:30,100,grid", 30, 100, ("uniform",), (0.05,)),
    # The disruptions of SPEC §6b, each at least once.
    _case(P5, 100, 2000, own={"action-uniform": [0.1]}),
    _case(SMALL, 100, 2000, own={"dropout": [0.3]}),
    _case(FIELD, 60, 200, own={"delay": [2]}),
    _case(FIELD, 40, 300, own={"environment-uniform": [0.1]}),
    _case(SMALL, 100, 100, own={"environment-worst": [0.1]}),  # 2^12 vertices, every one flown
    _case(FIELD, 100, 100, own={"failure": [0.5]}),
    _case(SMALL, 100, 100, own={"action-optimal": [0.1]}, settings={"action-optimal": {"generations": 10}}),
    # A lattice head (5^3 outputs): its shift certificate and argmax margin.
    _case(SMALL, 100, 400, ("uniform",), (0.05,), head="lattice"),
    # A wide network, whose passes are multiply-adds more than activations (policies may be
    # up to 4,096 wide: without it the fit can price a multiply-add at 0).
    _case(SMALL, 100, 400, ("uniform",), (0.05,), hidden=(512, 512)),
]
# Held out of the fit: other scenarios, lengths, sizes and settings.
CHECK: list[Case] = [
    _case(FIELD, None, 100, ("uniform", "pgd"), (0.05, 0.1), {"pgd": {"steps": 5}}),
    _case(FIELD, None, 500, ("uniform",), (0.05,)),
    _case(FIELD, None, 20, ("learned",), (0.05,), {"learned": {"iterations": 2}}),
    _case(FIELD, None, 10, ("optimal",), (0.05,), {"optimal": {"generations": 3, "restarts": 1}}),
    _case(P5, None, 1000, own={"delay": [1]}),
    _case(P5, None, 3000, own={"dropout": [0.3], "action-uniform": [0.1], "environment-uniform": [0.1]}),
    _case(P5, None, 100, own={"environment-worst": [0.1]}),  # 2^15: the local search
    _case(SMALL, None, 100, own={"failure": [0.3]}),
    _case(FIELD, 100, 100, own={"action-optimal": [0.1]}, settings={"action-optimal": {"generations": 3}}),
    _case(P5, None, 200, ("uniform", "pgd"), (0.05,), head="lattice", hidden=(128, 128)),
    _case(FIELD, 60, 100, ("uniform",), (0.05,), hidden=(1024, 1024)),
]
PROBE: Case = _case(SMALL, 100, 400, ("uniform",), (0.05,))
WARM: list[Case] = [
    _case(SMALL, 5, 2, ("uniform", "pgd", "critic"), (0.05,), critic=True),
    _case(SMALL, 5, 2, ("learned",), (0.05,), {"learned": {"iterations": 1}}),
    _case(SMALL, 5, 2, ("uniform",), (0.05,), head="lattice"),
]


def _scenario(ref: str, steps: int | None) -> Any:
    from harvest_core.sim.scenario import PRESETS, parse_scenario
    from harvest_core.sim.scenario_families import family_scenario
    from harvest_wire.scenario import MAX_DATA

    if ref.startswith("family:"):
        agents, targets, layout = ref.removeprefix("family:").split(",")
        scenario = parse_scenario(family_scenario(int(agents), int(targets), layout))  # type: ignore[arg-type]
    else:
        scenario = PRESETS[ref]
    # Every target holds DATA_SCALE times its data, so none completes: the case the estimate
    # prices (the channel skips a complete target's pairs; see the module's docstring).
    targets = [t.model_copy(update={"data": min(MAX_DATA, t.data * DATA_SCALE)}) for t in scenario.targets]
    update: dict[str, Any] = {"targets": targets} | ({} if steps is None else {"max_steps": steps})
    return scenario.model_copy(update=update)


def prepared(case: Case) -> tuple[Any, Any, list[Any]]:
    """(scenario, bundle, the cost model's parts) of a request."""
    from harvest_core.evaluation.cost import Network, request_work
    from harvest_core.evaluation.evaluate import check_request
    from harvest_core.policies.network import init_network

    scenario = _scenario(case["scenario"], case["steps"])
    critic = tuple(case["hidden"]) if case["critic"] else None
    net = init_network(scenario, hidden=case["hidden"], critic_hidden=critic, action_head=case["head"], seed=0)
    bundle = net.to_bundle()[0]
    checked = check_request(
        case["attacks"], case["epsilons"], case["settings"], bundle=bundle, attack_epsilons=case["attack_epsilons"]
    )
    return scenario, bundle, request_work(scenario, checked, Network.of_bundle(bundle), case["episodes"])


def units(case: Case) -> list[float]:
    """The request's units of work, summed over its parts, in FEATURES order."""
    return list(np.sum([p.work.vector() for p in prepared(case)[2]], axis=0))


def _run(case: Case, scenario: Any, bundle: Any) -> float:
    from harvest_core.evaluation.evaluate import evaluate

    # The garbage of the request before is collected now, not inside this one's timing: a
    # one-episode clusters-16x64 request took 0.046-0.061 s of CPU right after the 200-episode
    # 256 x 256 one, 0.027-0.028 s after a gc.collect() (20:26 UTC, load about 3).
    gc.collect()
    start = time.process_time()
    evaluate(
        scenario,
        bundle,
        attacks=case["attacks"],
        epsilons=case["epsilons"],
        attack_epsilons=case["attack_epsilons"],
        episodes=case["episodes"],
        attack_settings=case["settings"],
    )
    return time.process_time() - start


def measure(cases: Sequence[Case], repeats: int) -> tuple[list[float], list[list[float]]]:
    """Median CPU seconds of each request over `repeats` rounds (each round runs every request
    once, in order), and every round's figures. WARM runs once before, unmeasured: a process
    pays once what is loaded on first use (the compiled kernels; autograd and Adam: 2.5 s more
    for the first `learned`, measured), which a worker that has run one job no longer pays."""
    for case in WARM:
        _run(case, *prepared(case)[:2])
    ready = [prepared(c)[:2] for c in cases]
    rounds = [[_run(c, *r) for c, r in zip(cases, ready, strict=True)] for _ in range(repeats)]
    return [statistics.median(col) for col in zip(*rounds, strict=True)], rounds


def fit(x: np.ndarray, seconds: np.ndarray) -> np.ndarray:
    """Seconds per unit >= 0 minimising the sum of squared relative errors: x (cases, features)
    of units, seconds (cases,) measured. A feature no case uses is priced 0."""
    from scipy.optimize import nnls

    scale = np.where(x.max(axis=0) > 0, x.max(axis=0), 1.0)  # columns of comparable size
    w, _ = nnls((x / scale) / seconds[:, None], np.ones_like(seconds))
    return w / scale


def off(ratios: Sequence[float], tolerance: float, cpu: Sequence[float] | None = None, floor: float = 0.0) -> list[int]:
    """Indices of the ratios estimate / measured outside 1 +- tolerance; a request measured
    under `floor` CPU seconds (`cpu`, each request's) is off only when its estimate is more
    than tolerance x floor seconds from its CPU time (see FLOOR_S)."""
    cpu = cpu if cpu is not None else [math.inf] * len(ratios)
    return [
        i
        for i, (r, c) in enumerate(zip(ratios, cpu, strict=True))
        if not (1 - tolerance <= r <= 1 + tolerance) and not (c < floor and abs(r - 1) * c <= tolerance * floor)
    ]


def label(case: Case) -> str:
    steps = case["steps"] if case["steps"] is not None else "all"
    settings = json.dumps(case["settings"], separators=(",", ":")) if case["settings"] else ""
    own = json.dumps(case["attack_epsilons"], separators=(",", ":")) if case["attack_epsilons"] else ""
    attacks = "+".join(a for a in case["attacks"] if a not in (case["attack_epsilons"] or {}))
    head = " lattice" if case["head"] == "lattice" else ""
    eps = f" eps={case['epsilons']}" if case["epsilons"] else ""
    what = attacks or ("" if own else "none")
    return f"{case['scenario']} steps={steps} E={case['episodes']} {what}{eps}{own} h={case['hidden']}{head} {settings}"


def table(cases: Sequence[Case], cpu: Sequence[float], estimated: Sequence[float], title: str) -> list[float]:
    """Prints each request's CPU seconds against its estimate; returns estimate / CPU."""
    print(f"\n{title}\n{'CPU s':>8} {'estimate s':>10} {'est/CPU':>7}  request")
    ratios = [e / c for e, c in zip(estimated, cpu, strict=True)]
    for case, c, e, r in zip(cases, cpu, estimated, ratios, strict=True):
        print(f"{c:8.3f} {e:10.3f} {r:7.2f}  {label(case)}")
    errors = [abs(r - 1) for r in ratios]
    print(f"|estimate / CPU - 1|: median {statistics.median(errors):.1%}, worst {max(errors):.1%}")
    return ratios


def main(argv: list[str] | None = None) -> int:
    import torch
    from threadpoolctl import threadpool_limits

    from harvest_core import __version__
    from harvest_core.evaluation.cost import COEFFICIENTS_PATH, FEATURES, Coefficients

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="rounds over every request (medians are kept)")
    parser.add_argument("--check-only", action="store_true", help="check --coefficients, fit nothing")
    parser.add_argument("--coefficients", type=Path, default=COEFFICIENTS_PATH, help="the file --check-only checks")
    parser.add_argument("--out", type=Path, help="where the fit is written (required unless --check-only)")
    parser.add_argument("--tolerance", type=float, default=0.3, help="the bar: |estimate / CPU - 1| at most this")
    parser.add_argument(
        "--floor", type=float, default=FLOOR_S, help="CPU s below which the bar is tolerance x floor seconds"
    )
    parser.add_argument("--normalise", action="store_true", help="divide measured times by the probe's slow-down")
    parser.add_argument("--json", type=Path, help="also write the measured figures here")
    args = parser.parse_args(argv)
    if not args.check_only and args.out is None:
        parser.error("a fit needs --out FILE (harvest_core/evaluation/cost_coefficients.json to ship it)")
    torch.set_num_threads(1)
    # One BLAS thread too, as a worker runs (workers.worker): numpy's second OpenBLAS thread spins
    # on the other core, and the certificate's products made one request cost 0.38-1.61 s of CPU
    # instead of a steady 0.32 s (clusters-16x64, 256 x 256, 200 episodes, uniform).
    blas = threadpool_limits(limits=1, user_api="blas")
    cases = [*CALIBRATION, *CHECK, PROBE]
    print(f"load average before: {' '.join(f'{v:.2f}' for v in _load())}; {len(cases)} requests x {args.repeats}")
    cpu, rounds = measure(cases, args.repeats)
    probe = cpu.pop()
    x = np.array([units(c) for c in cases[:-1]])
    n = len(CALIBRATION)
    figures: dict[str, Any] = {"load_average": _load(), "probe_cpu_s": probe, "rounds": rounds}
    if args.check_only:
        stored = json.loads(args.coefficients.read_text())
        per_unit = np.array([stored["seconds_per_unit"][f] for f in FEATURES])
        slow = probe / stored["calibration"]["probe_cpu_s"] if "probe_cpu_s" in stored["calibration"] else 1.0
        print(f"probe: {probe:.3f} s CPU now, {slow:.2f}x its figure at the fit")
        if args.normalise:
            cpu = [c / slow for c in cpu]
    else:
        per_unit = fit(x[:n], np.array(cpu[:n]))
        ratios = (x[:n] @ per_unit) / np.array(cpu[:n])
        errors = np.abs(ratios - 1)
        calibration = {
            "command": COMMAND,
            "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{platform.machine()} {platform.processor() or platform.system()}, "
            f"torch {torch.__version__}, 1 thread",
            "harvest_version": __version__,
            "requests": n,
            "repeats": args.repeats,
            "load_average": [round(v, 2) for v in _load()],
            "probe_cpu_s": round(probe, 4),
            "median_relative_error": round(float(np.median(errors)), 4),
            "worst_relative_error": round(float(errors.max()), 4),
        }
        seconds = {name: float(v) for name, v in zip(FEATURES, per_unit, strict=True)}
        args.out.write_text(json.dumps({"seconds_per_unit": seconds, "calibration": calibration}, indent=2) + "\n")
        print(f"wrote {args.out}: " + ", ".join(f"{k} {v:.3g}" for k, v in seconds.items()))
    estimated = list(x @ per_unit)
    Coefficients({f: float(v) for f, v in zip(FEATURES, per_unit, strict=True)})  # the same prices as estimate()
    ratios = table(CALIBRATION, cpu[:n], estimated[:n], "calibration requests (the fit's)")
    ratios += table(CHECK, cpu[n:], estimated[n:], "held-out requests (not in the fit)")
    bad = off(ratios, args.tolerance, cpu, args.floor)
    figures |= {"requests": [label(c) for c in cases[:-1]], "cpu_s": cpu, "estimate_s": estimated, "ratios": ratios}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in _load())}")
    for i in bad:
        print(f"OFF: {label(cases[i])}: estimate / CPU {ratios[i]:.2f}")
    bar = f"+-{args.tolerance:.0%} of CPU time (+-{args.tolerance * args.floor:.2g} s under {args.floor:.2g} s)"
    print(f"within {bar} on all {len(ratios)}: " + ("yes" if not bad else "NO"))
    blas.restore_original_limits()
    return 1 if bad else 0


def _load() -> list[float]:
    import os

    return list(os.getloadavg())


if __name__ == "__main__":
    sys.exit(main())
