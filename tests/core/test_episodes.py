"""Per-episode outcomes beside the report: evaluate's on_episodes hands over exactly the episodes
each condition was scored on (its statistics recomputed from them are the report's), the report
is the same with and without it, and the CSV and the stored form carry the floats exactly."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from harvest_core.errors import HarvestError
from harvest_core.evaluation.episodes import COLUMNS, EpisodeTable, decode, encode, episodes_csv
from harvest_core.evaluation.evaluate import condition_seed, evaluate
from harvest_core.evaluation.report import ect_stats
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import load_scenario

POLICY = "policies/paper-4-targets.safetensors"


@pytest.fixture(scope="module")
def run() -> tuple[dict, list[EpisodeTable], dict]:
    scenario, bundle = load_scenario("preset:paper-4-targets"), load_bundle(POLICY)
    request = {
        "attacks": ["uniform", "pgd", "failure"],
        "epsilons": [0.05],
        "attack_epsilons": {"failure": [0.5]},
        "episodes": 6,
        "seed": 3,
        "radius": {"attack": "uniform", "max_epsilon": 0.1, "tolerance": 0.08},
        "gate": {"max_degradation": 0.5},
    }
    tables: list[EpisodeTable] = []
    with_tables = evaluate(scenario, bundle, **request, on_episodes=tables.append)
    without = evaluate(scenario, bundle, **request)
    return with_tables, tables, without


def test_the_report_is_the_same_with_and_without_the_tables(run: tuple[dict, list[EpisodeTable], dict]) -> None:
    with_tables, _, without = run
    assert json.dumps(with_tables, sort_keys=True) == json.dumps(without, sort_keys=True)


def test_one_table_per_condition_in_the_reports_order_none_for_the_radius_probes(
    run: tuple[dict, list[EpisodeTable], dict],
) -> None:
    report, tables, _ = run
    assert report["robustness_radius"] is not None  # the probes ran, and handed nothing over
    assert [(t.attack, t.epsilon) for t in tables] == [(c["attack"], c["epsilon"]) for c in report["conditions"]]
    assert [len(t) for t in tables] == [c["episodes"] for c in report["conditions"]]  # failure: one per agent


def test_the_tables_are_the_episodes_the_report_summarises(run: tuple[dict, list[EpisodeTable], dict]) -> None:
    report, tables, _ = run
    for table, condition in zip(tables, report["conditions"], strict=True):
        rng = np.random.default_rng(condition_seed(report["seed"], table.attack + "/stats", table.epsilon))
        assert ect_stats(table.ect, rng).model_dump(mode="json") == condition["ect"]
        assert float(table.completed.mean()) == condition["completion_rate"]
        assert float(table.steps.astype(np.float64).mean()) == pytest.approx(condition["steps_mean"], rel=1e-12)
        assert float(table.hover_time.mean()) == pytest.approx(condition["hover_time_mean"], rel=1e-12)
        assert float(table.travel_time.mean()) == pytest.approx(condition["travel_time_mean"], rel=1e-12)


def test_the_csv_reads_back_to_the_same_floats(run: tuple[dict, list[EpisodeTable], dict]) -> None:
    _, tables, _ = run
    rows = list(csv.DictReader(io.StringIO(episodes_csv(tables))))
    assert list(rows[0]) == list(COLUMNS)
    assert len(rows) == sum(len(t) for t in tables)
    at = 0
    for table in tables:
        mine = rows[at : at + len(table)]
        at += len(table)
        assert {(r["attack"], float(r["epsilon"])) for r in mine} == {(table.attack, table.epsilon)}
        assert [int(r["episode"]) for r in mine] == list(range(len(table)))
        assert np.array_equal(np.array([float(r["ect"]) for r in mine]), table.ect)
        assert [r["completed"] == "1" for r in mine] == table.completed.tolist()
        assert [int(r["steps"]) for r in mine] == table.steps.tolist()
        assert np.array_equal(np.array([float(r["travel_time"]) for r in mine]), table.travel_time)


def test_stored_tables_decode_exactly_and_damage_is_a_clear_error(run: tuple[dict, list[EpisodeTable], dict]) -> None:
    _, tables, _ = run
    for table in tables:
        back = decode(encode(table))
        assert (back.attack, back.epsilon) == (table.attack, table.epsilon)
        for name in ("ect", "completed", "steps", "hover_time", "travel_time"):
            assert (
                np.array_equal(getattr(back, name), getattr(table, name))
                and getattr(back, name).dtype == getattr(table, name).dtype
            )
    assert encode(tables[1]) == encode(tables[1])  # same table, same bytes (a content-keyed store)
    with pytest.raises(HarvestError, match="unreadable"):
        decode(b"not gzip")
    import gzip

    with pytest.raises(HarvestError, match="unequal length"):
        body = json.loads(gzip.decompress(encode(tables[0])))
        body["ect"] = body["ect"][:-1]
        decode(gzip.compress(json.dumps(body).encode()))
