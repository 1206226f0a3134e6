"""benchmarks/api_throughput.py's figures from its rounds (no server is started here)."""

from __future__ import annotations

from typing import Any

from benchmarks.api_throughput import summarise


def _round(cpu_s: float, requests: int) -> dict[str, Any]:
    return {"server_cpu_s": cpu_s, "requests": requests, "server_cpu_ms_per_request": 1000 * cpu_s / requests}


def test_the_ratio_over_all_rounds_and_the_median_of_the_rounds_ratios() -> None:
    rounds = {
        "harvest": [_round(1.2, 1000), _round(1.3, 1000), _round(3.0, 1000)],  # the last round disturbed
        "bare": [_round(1.0, 1000), _round(1.0, 1000), _round(1.0, 1000)],
    }
    got = summarise(rounds)
    assert got["harvest_cpu_ms_per_request"] == 1.833 and got["bare_cpu_ms_per_request"] == 1.0
    assert got["ratio"] == 1.83
    assert got["round_ratios"] == [1.2, 1.3, 3.0] and got["median_round_ratio"] == 1.3


def test_rounds_without_a_cpu_reading_give_no_ratio() -> None:
    rounds = {"harvest": [{"server_cpu_s": None, "requests": 10, "server_cpu_ms_per_request": None}], "bare": []}
    rounds["bare"] = list(rounds["harvest"])
    got = summarise(rounds)
    assert got["ratio"] is None and got["median_round_ratio"] is None and got["round_ratios"] == []
