"""Calibrate the cost model (harvest_core.evaluation.cost) on this machine, then check it on a 10 x 60 network.

1. Calibration: times `evaluate` on a set of requests that vary each kind of work the model
   counts (conditions, episodes, max_steps, agents, targets, layer sizes, every attack and its
   settings, certificates), counts each request's units with `harvest_core.evaluation.cost.request_work`,
   and fits seconds per unit by non-negative least squares on relative errors. Writes the
   coefficients to harvest_core/evaluation/cost_coefficients.json (--out) and prints the fit: measured,
   estimated and their ratio per request, and the median and worst relative error.
2. Check (issue 15, "a 10 x 60 scenario evaluates within the cost model's estimate, +-30 %"):
   requests on preset:field-10x60 at its full max_steps, none of them among the calibration
   requests, timed against the estimate just written; prints each ratio.

One torch thread, as the workers run. Random policies of each scenario's shape (a random
policy never completes, so every episode runs to max_steps, the case the estimate prices).

Usage: python benchmarks/cost_calibration.py [--repeats 2] [--check-only] [--out FILE]
After a change to the evaluator's speed (a faster kernel), rerun this one command.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from harvest_core import __version__
from harvest_core.evaluation.cost import (
    COEFFICIENTS_PATH,
    FEATURES,
    Coefficients,
    Network,
    estimate,
    request_work,
)
from harvest_core.evaluation.evaluate import check_request, evaluate
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import PRESETS, Scenario, parse_scenario
from harvest_core.sim.scenario_families import family_scenario

Case = dict[str, Any]


def _scenario(ref: str, steps: int | None) -> Scenario:
    if ref.startswith("family:"):
        agents, targets, layout = ref.removeprefix("family:").split(",")
        scenario = parse_scenario(family_scenario(int(agents), int(targets), layout))  # type: ignore[arg-type]
    else:
        scenario = PRESETS[ref]
    return scenario if steps is None else scenario.model_copy(update={"max_steps": steps})


def _case(
    scenario: str,
    steps: int | None,
    episodes: int,
    attacks: tuple[str, ...] = (),
    epsilons: tuple[float, ...] = (),
    settings: dict[str, Any] | None = None,
    hidden: tuple[int, ...] = (64, 64),
    critic: bool = False,
) -> Case:
    return {
        "scenario": scenario,
        "steps": steps,
        "episodes": episodes,
        "attacks": list(attacks),
        "epsilons": list(epsilons),
        "settings": settings,
        "hidden": list(hidden),
        "critic": critic,
    }


SMALL, FIELD, CLUSTERS = "paper-4-targets", "field-10x60", "clusters-16x64"
CALIBRATION: list[Case] = [
    _case(SMALL, 100, 100),
    _case(SMALL, 100, 2000, ("uniform",), (0.05,)),
    _case(SMALL, 100, 400, ("uniform",), (0.02, 0.05, 0.1, 0.2)),
    _case("paper-5-targets", 100, 4000, ("uniform",), (0.05,), hidden=(16,)),
    _case(SMALL, 100, 200, ("pgd",), (0.05,), {"pgd": {"steps": 5}}),
    _case(SMALL, 60, 100, ("critic",), (0.05,), {"critic": {"steps": 3}}, critic=True),
    _case(SMALL, 100, 10, ("learned",), (0.05,), {"learned": {"iterations": 2}}),
    _case(
        SMALL,
        60,
        10,
        ("optimal",),
        (0.05,),
        {"optimal": {"generations": 10, "restarts": 1, "warm_start_iterations": 1}},
    ),
    _case(FIELD, 60, 300, ("uniform",), (0.05,)),
    _case(FIELD, 20, 1000, ("uniform",), (0.05,)),
    _case(FIELD, 40, 100, ("pgd",), (0.05,)),
    _case(FIELD, 60, 10, ("learned",), (0.05,), {"learned": {"iterations": 1}}),
    _case(CLUSTERS, 50, 200, ("uniform",), (0.05,), hidden=(256, 256)),
    _case(CLUSTERS, 50, 1),
    # Long episodes of a few rows on a large network: per-step overheads, not per-pair work,
    # dominate there (the learned adversary's 8-episode rollouts, its 1-episode evaluation).
    _case(CLUSTERS, 200, 8, ("learned",), (0.05,), {"learned": {"iterations": 1}}),
    _case("family:30,100,grid", 30, 100, ("uniform",), (0.05,)),
]
# The done-when check: the 10 x 60 preset as it is (350 steps), requests unlike any above.
CHECK: list[Case] = [
    _case(FIELD, None, 100, ("uniform", "pgd"), (0.05, 0.1), {"pgd": {"steps": 5}}),
    _case(FIELD, None, 500, ("uniform",), (0.05,)),
    _case(FIELD, None, 20, ("learned",), (0.05,), {"learned": {"iterations": 2}}),
]


def _bundle(scenario: Scenario, case: Case) -> Any:
    critic = tuple(case["hidden"]) if case["critic"] else None
    return init_network(scenario, hidden=case["hidden"], critic_hidden=critic, seed=0).to_bundle()[0]


def parts_of(case: Case) -> tuple[Scenario, Any, list[Any]]:
    scenario = _scenario(case["scenario"], case["steps"])
    bundle = _bundle(scenario, case)
    checked = check_request(case["attacks"], case["epsilons"], case["settings"], bundle=bundle)
    return scenario, bundle, request_work(scenario, checked, Network.of_bundle(bundle), case["episodes"])


def measure(case: Case, repeats: int) -> tuple[float, float]:
    """(CPU seconds, wall seconds) of the least disturbed of `repeats` runs. CPU time, because
    the machine is shared: wall time also counts the waits for a core that others hold."""
    scenario, bundle, _ = parts_of(case)
    times = []
    for _ in range(repeats):
        cpu, wall = time.process_time(), time.perf_counter()
        evaluate(
            scenario,
            bundle,
            attacks=case["attacks"],
            epsilons=case["epsilons"],
            episodes=case["episodes"],
            attack_settings=case["settings"],
        )
        times.append((time.process_time() - cpu, time.perf_counter() - wall))
    return min(times)


def label(case: Case) -> str:
    steps = case["steps"] if case["steps"] is not None else "all"
    settings = json.dumps(case["settings"], separators=(",", ":")) if case["settings"] else ""
    return (
        f"{case['scenario']} steps={steps} E={case['episodes']} {'+'.join(case['attacks']) or 'none'} "
        f"eps={case['epsilons']} h={case['hidden']} {settings}"
    )


def fit(cases: list[Case], seconds: list[float]) -> dict[str, float]:
    """Seconds per unit >= 0, minimising the sum of squared relative errors."""
    from scipy.optimize import nnls

    x = np.array([np.sum([p.work.vector() for p in parts_of(c)[2]], axis=0) for c in cases])
    t = np.array(seconds)
    scale = np.where(x.max(axis=0) > 0, x.max(axis=0), 1.0)  # columns of comparable size
    w, _ = nnls((x / scale) / t[:, None], np.ones_like(t))
    return {name: float(v) for name, v in zip(FEATURES, w / scale, strict=True)}


def report(
    cases: list[Case], measured: list[tuple[float, float]], coefficients: Coefficients, title: str
) -> list[float]:
    """Prints each request's CPU and wall seconds against the estimate; returns estimate / CPU."""
    print(f"\n{title}\n{'CPU s':>9} {'wall s':>9} {'estimate s':>11} {'est/CPU':>8} {'est/wall':>8}  request")
    ratios = []
    for case, (cpu, wall) in zip(cases, measured, strict=True):
        estimated = estimate(parts_of(case)[2], coefficients).seconds
        ratios.append(estimated / cpu)
        print(f"{cpu:9.3f} {wall:9.3f} {estimated:11.3f} {estimated / cpu:8.2f} {estimated / wall:8.2f}  {label(case)}")
    errors = [abs(r - 1) for r in ratios]
    print(f"relative error |estimate / CPU - 1|: median {statistics.median(errors):.1%}, worst {max(errors):.1%}")
    return ratios


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--repeats", type=int, default=2, help="runs per calibration request (the least disturbed is kept)"
    )
    parser.add_argument(
        "--check-only", action="store_true", help="only the 10 x 60 check, with the coefficients in --out"
    )
    parser.add_argument("--out", type=Path, default=COEFFICIENTS_PATH, help="coefficients file to write (and check)")
    parser.add_argument("--json", type=Path, help="also write the measured figures here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    figures: dict[str, Any] = {}
    if not args.check_only:
        measured = [measure(c, args.repeats) for c in CALIBRATION]
        per_unit = fit(CALIBRATION, [cpu for cpu, _ in measured])
        ratios = report(CALIBRATION, measured, Coefficients(per_unit), "calibration (fitted on these requests)")
        errors = [abs(r - 1) for r in ratios]
        calibration = {
            "command": "python benchmarks/cost_calibration.py",
            "date": datetime.now(UTC).strftime("%Y-%m-%d"),
            "machine": f"{platform.machine()} {platform.processor() or platform.system()}, "
            f"torch {torch.__version__}, 1 thread",
            "harvest_version": __version__,
            "requests": len(CALIBRATION),
            "median_relative_error": round(statistics.median(errors), 4),
            "worst_relative_error": round(max(errors), 4),
        }
        args.out.write_text(json.dumps({"seconds_per_unit": per_unit, "calibration": calibration}, indent=2) + "\n")
        print(f"wrote {args.out}")
        figures["calibration"] = {
            "requests": [label(c) for c in CALIBRATION],
            "cpu_wall_seconds": measured,
            "ratios": ratios,
            **calibration,
        }
    coefficients = Coefficients(json.loads(args.out.read_text())["seconds_per_unit"])
    measured = [measure(c, 1) for c in CHECK]
    ratios = report(
        CHECK,
        measured,
        coefficients,
        "check: preset:field-10x60 (10 agents x 60 targets, 350 steps), held out of the fit",
    )
    figures["check"] = {"requests": [label(c) for c in CHECK], "cpu_wall_seconds": measured, "ratios": ratios}
    within = all(0.7 <= r <= 1.3 for r in ratios)
    print("within +-30 % of CPU time: " + ("yes" if within else "NO"))
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0 if within else 1


if __name__ == "__main__":
    sys.exit(main())
