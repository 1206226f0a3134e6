"""benchmarks/cost_calibration.py without timing anything: the fit recovers known prices from
synthetic measurements, the check flags a request off by more than the tolerance (an absolute
one under the floor), main() checks tiny requests end to end with stood-in CPU times, the
calibration set covers every attack of the registry and determines every price, the held-out
requests are not in it, and the shipped coefficients price every attack."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from harvest_core.attacks import ATTACKS
from harvest_core.evaluation.cost import FEATURES, Network, Work, estimate, load_coefficients, request_work
from harvest_core.evaluation.evaluate import check_request
from harvest_core.sim.scenario import PRESETS

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def calibration():
    spec = importlib.util.spec_from_file_location("cost_calibration", REPO / "benchmarks" / "cost_calibration.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["cost_calibration"] = module
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


@pytest.fixture(scope="module")
def units(calibration):
    return np.array([calibration.units(c) for c in calibration.CALIBRATION])


def test_the_fit_recovers_the_prices_that_made_synthetic_measurements(calibration, units) -> None:
    rng = np.random.default_rng(0)
    true = np.array([rng.uniform(0.5, 2.0) * 10.0 ** -(3 + 2 * i % 9) for i in range(len(FEATURES))])
    seconds = units @ true
    found = calibration.fit(units, seconds)
    assert np.allclose(units @ found, seconds, rtol=1e-6)
    assert calibration.off(list((units @ found) / seconds), 0.3) == []
    # Noise of +-10 % on each measurement: the fit stays within the bar on every request.
    noisy = seconds * rng.uniform(0.9, 1.1, len(seconds))
    assert calibration.off(list((units @ calibration.fit(units, noisy)) / noisy), 0.3) == []


def test_the_calibration_set_determines_every_price(units) -> None:
    """Each kind of work varies independently across the requests (full column rank), so no price
    is fitted from the others' leftovers."""
    assert np.linalg.matrix_rank(units / units.max(axis=0)) == len(FEATURES)


def test_the_check_flags_what_is_off_and_only_that(calibration) -> None:
    assert calibration.off([1.0, 0.71, 1.29, 0.69, 1.31, 2.0], 0.3) == [3, 4, 5]


def test_under_the_floor_the_bar_is_absolute(calibration) -> None:
    """Below 0.2 s of CPU a request may be off by 0.3 x 0.2 = 0.06 s, not by 30 %."""
    ratios, cpu = [1.36, 1.36, 0.5, 2.0, 0.69], [0.135, 0.3, 0.05, 0.1, 0.19]
    assert calibration.off(ratios, 0.3, cpu, 0.2) == [1, 3]  # 0.3 s is over it; 0.1 s off by 0.1 s
    assert calibration.off(ratios, 0.3, cpu, 0.0) == [0, 1, 2, 3, 4]
    assert calibration.FLOOR_S == 0.2


def test_every_attack_of_the_registry_is_calibrated_and_the_held_out_requests_are_not_in_the_fit(calibration) -> None:
    fitted = {a for c in calibration.CALIBRATION for a in c["attacks"]} | {"none"}
    assert fitted == set(ATTACKS)
    assert {calibration.label(c) for c in calibration.CHECK}.isdisjoint(
        calibration.label(c) for c in calibration.CALIBRATION
    )
    assert any(c["head"] == "lattice" for c in calibration.CALIBRATION + calibration.CHECK)


@pytest.mark.parametrize("attack", sorted(set(ATTACKS) - {"none"}))
def test_the_shipped_coefficients_price_every_attack(attack) -> None:
    coefficients = load_coefficients()
    assert set(coefficients.seconds) == set(FEATURES)
    eps = {"delay": 1.0, "failure": 0.5}.get(attack, 0.1)
    checked = check_request([attack], [], attack_epsilons={attack: [eps]}, n_agents=3)
    parts = estimate(
        request_work(PRESETS["paper-4-targets"], checked, Network(3, 4, [10, 64, 64, 6], [10, 64, 64, 1]), 100),
        coefficients,
    ).parts
    assert parts["conditions"] > 0


def test_the_check_on_a_tiny_case_passes_within_the_bar_and_names_a_request_off(
    calibration, monkeypatch, capsys
) -> None:
    """main() end to end on tiny requests, their CPU time stood in by the shipped estimate
    times a known factor: --check-only exits 0 within +-30 %, 1 naming the request outside."""
    tiny = calibration._case("paper-4-targets", 5, 3, ("uniform",), (0.05,))
    other = calibration._case("paper-5-targets", 5, 2)
    monkeypatch.setattr(calibration, "CALIBRATION", [tiny])
    monkeypatch.setattr(calibration, "CHECK", [other])
    monkeypatch.setattr(calibration, "PROBE", tiny)
    monkeypatch.setattr(calibration, "WARM", [])
    priced = load_coefficients()
    factors = {calibration.label(tiny): 1.2, calibration.label(other): 1.0}

    def run(case, scenario, bundle):  # the estimate, off by the case's factor
        return factors[calibration.label(case)] * priced.price(
            sum((p.work for p in calibration.prepared(case)[2]), Work())
        )

    monkeypatch.setattr(calibration, "_run", run)
    relative = ["--check-only", "--repeats", "1", "--floor", "0"]
    assert calibration.main(relative) == 0
    factors[calibration.label(other)] = 1.5  # estimate / CPU 0.67
    assert calibration.main(relative) == 1
    assert f"OFF: {calibration.label(other)}: estimate / CPU 0.67" in capsys.readouterr().out
    # Both are far under the 0.2 s floor: within 0.06 s, so the default check passes.
    assert calibration.main(["--check-only", "--repeats", "1"]) == 0
