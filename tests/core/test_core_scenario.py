"""SPEC §1: scenario validation names the bad field; presets; canonical JSON and its sha256."""

from __future__ import annotations

import hashlib
import json

import pytest

from harvest_core.errors import ScenarioError
from harvest_core.sim.scenario import (
    PRESETS,
    canonical_json,
    load_scenario,
    parse_scenario,
    scenario_sha256,
)

GOOD = {
    "name": "ok",
    "targets": [
        {"position": [3, 1], "data": 5, "bandwidth": 0.5, "k": 0.7},
        {"position": [7, 1], "data": 6, "bandwidth": 1.0, "k": 0.7},
    ],
    "agents": [{"start": [0, 1], "final": [7, 9]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 100,
    "arrive_tol": 0.05,
    "bounds": [[0, 10], [0, 10]],
}


def changed(path: str, value):
    """GOOD with the field at dotted `path` (list indices as numbers) set to value."""
    data = json.loads(json.dumps(GOOD))
    *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]
    node = data
    for p in parents:
        node = node[p]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return data


_DELETE = object()


def test_good_scenario_parses() -> None:
    sc = parse_scenario(GOOD)
    assert sc.n_agents == 1 and sc.n_targets == 2 and sc.obs_dim == 4
    assert parse_scenario(json.dumps(GOOD)) == sc
    assert parse_scenario(json.dumps(GOOD).encode()) == sc
    # bounds are optional (null = unbounded), name too.
    assert parse_scenario(changed("bounds", None)).bounds is None
    assert parse_scenario(changed("name", _DELETE)).name
    # termination: "data" when absent (SPEC §4), "arrival" on request.
    assert sc.termination == "data"
    assert parse_scenario(changed("termination", "arrival")).termination == "arrival"


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("targets.0.data", -1, "targets[0].data"),
        ("targets.1.data", -1e-12, "targets[1].data"),
        ("targets.0.bandwidth", 0, "targets[0].bandwidth"),
        ("targets.0.bandwidth", -2, "targets[0].bandwidth"),
        ("targets.0.k", 0, "targets[0].k"),
        ("height", 0, "height"),
        ("height", -0.5, "height"),
        ("rho_max", 0, "rho_max"),
        ("arrive_tol", -0.01, "arrive_tol"),
        ("max_steps", 0, "max_steps"),
        ("max_steps", -3, "max_steps"),
        ("max_steps", 1.5, "max_steps"),
        ("max_steps", True, "max_steps"),
        ("agents", [], "agents"),
        ("targets", [], "targets"),
        ("agents", _DELETE, "agents"),
        ("height", _DELETE, "height"),
        ("surprise", 1, "surprise"),
        ("targets.0.colour", "red", "targets[0].colour"),
        ("termination", "home", "termination"),
        ("termination", None, "termination"),
        ("termination", 1, "termination"),
        ("agents.0.speed", 2, "agents[0].speed"),
        ("targets.0.position", [1, 2, 3], "targets[0].position"),
        ("agents.0.start", [1], "agents[0].start"),
        ("bounds", [[0, 10]], "bounds"),
        ("bounds", [[5, 4], [0, 10]], "bounds[0]"),
        ("bounds", [[0, 10], [10, 0]], "bounds[1]"),
        ("agents.0.final", [11, 9], "agents[0].final"),
        ("agents.0.start", [0, -1], "agents[0].start"),
        ("name", "x" * 201, "name"),
    ],
)
def test_bad_field_is_named(path: str, value, field: str) -> None:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(changed(path, value))
    message = str(info.value)
    assert field in message, message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("path", "field"),
    [
        ("height", "height"),
        ("targets.0.data", "targets[0].data"),
        ("targets.1.position.0", "targets[1].position[0]"),
        ("agents.0.final.1", "agents[0].final"),
        ("bounds.0.1", "bounds[0]"),
        ("rho_max", "rho_max"),
        ("arrive_tol", "arrive_tol"),
        ("targets.0.k", "targets[0].k"),
        ("targets.0.bandwidth", "targets[0].bandwidth"),
    ],
)
@pytest.mark.parametrize("literal", ["1e999", "-1e999", "NaN", "Infinity"])
def test_non_finite_numbers_in_json_are_refused(path: str, field: str, literal: str) -> None:
    text = json.dumps(changed(path, "__X__")).replace('"__X__"', literal)
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text)
    assert field in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("targets.0.data", True, "targets[0].data"),
        ("height", "0.5", "height"),
        ("max_steps", "100", "max_steps"),
        ("targets.0.position", ["3", 1], "targets[0].position"),
    ],
)
def test_non_numbers_are_refused(path: str, value, field: str) -> None:
    """SPEC §1: numbers. A JSON true or a string is not a number, so it is a validation error
    naming the field, not silently converted (max_steps already refuses booleans)."""
    with pytest.raises(ScenarioError) as info:
        parse_scenario(changed(path, value))
    assert field in str(info.value)


def test_not_json_and_not_an_object() -> None:
    with pytest.raises(ScenarioError, match="JSON"):
        parse_scenario("{nope")
    with pytest.raises(ScenarioError, match="object"):
        parse_scenario("[1, 2]")
    with pytest.raises(ScenarioError):
        parse_scenario(b"\xff\xfe")


def test_edge_values_that_are_valid() -> None:
    sc = parse_scenario(changed("targets.0.data", 0))
    assert sc.targets[0].data == 0.0
    assert parse_scenario(changed("arrive_tol", 0)).arrive_tol == 0.0
    assert parse_scenario(changed("max_steps", 1)).max_steps == 1
    assert parse_scenario(changed("max_steps", 7.0)).max_steps == 7
    assert isinstance(parse_scenario(changed("max_steps", 7.0)).max_steps, int)
    # On the bound is inside.
    assert parse_scenario(changed("agents.0.final", [10, 10])).agents[0].final == (10.0, 10.0)


SPEC_PRESETS = {
    "paper-4-targets": {
        "targets": [((3, 1), 5, 0.5), ((7, 1), 6, 1.0), ((7, 5), 3, 1.5), ((7, 7), 3, 2.0)],
        "agents": [((0, 1), (7, 9))] * 3,
    },
    "paper-5-targets": {
        "targets": [((3, 1), 5, 0.5), ((6, 7), 6, 1.0), ((8, 2), 3, 1.5), ((1, 6), 4, 2.0), ((3, 9), 4, 2.5)],
        "agents": [((0, 0), (9, 6)), ((0, 0), (5, 5)), ((0, 0), (7, 8))],
    },
}


def spec_preset(name: str) -> dict:
    spec = SPEC_PRESETS[name]
    return {
        "name": name,
        "targets": [
            {"position": [float(p[0]), float(p[1])], "data": float(d), "bandwidth": float(b), "k": 0.7}
            for p, d, b in spec["targets"]
        ],
        "agents": [
            {"start": [float(s[0]), float(s[1])], "final": [float(f[0]), float(f[1])]} for s, f in spec["agents"]
        ],
        "height": 0.5,
        "rho_max": 1.0,
        "max_steps": 100,
        "arrive_tol": 0.05,
        "termination": "data",
        "bounds": [[0.0, 10.0], [0.0, 10.0]],
    }


def test_presets_are_exactly_the_spec() -> None:
    # The SPEC's two, exactly; beyond them only the scenario families' larger presets (issue
    # 15), each what its family gives for its arguments.
    from harvest_core.sim.scenario_families import FAMILY_PRESETS, family_scenario

    assert set(PRESETS) == set(SPEC_PRESETS) | set(FAMILY_PRESETS) and not set(SPEC_PRESETS) & set(FAMILY_PRESETS)
    for name, args in FAMILY_PRESETS.items():
        assert PRESETS[name].model_dump(mode="json") == parse_scenario(family_scenario(*args, name=name)).model_dump(
            mode="json"
        )
    for name in SPEC_PRESETS:
        assert PRESETS[name].model_dump(mode="json") == spec_preset(name)
        assert load_scenario(f"preset:{name}") == PRESETS[name]
        # A preset passes its own validation.
        assert parse_scenario(spec_preset(name)) == PRESETS[name]


def test_unknown_preset_and_unreadable_file(tmp_path) -> None:
    with pytest.raises(ScenarioError, match="unknown preset 'nope'"):
        load_scenario("preset:nope")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(str(tmp_path / "missing.json"))
    path = tmp_path / "s.json"
    path.write_text(json.dumps(GOOD))
    assert load_scenario(str(path)) == parse_scenario(GOOD)


def test_canonical_json_is_sorted_without_spaces() -> None:
    sc = PRESETS["paper-4-targets"]
    text = canonical_json(sc)
    want = json.dumps(spec_preset("paper-4-targets"), sort_keys=True, separators=(",", ":"))
    assert text == want
    assert " " not in text
    assert scenario_sha256(sc) == hashlib.sha256(want.encode()).hexdigest()


def test_sha256_is_stable_and_pinned() -> None:
    # A change here changes every stored report's scenario_sha256: do it on purpose only.
    assert scenario_sha256(PRESETS["paper-4-targets"]) == PAPER4_SHA256
    assert scenario_sha256(PRESETS["paper-5-targets"]) == PAPER5_SHA256


PAPER4_SHA256 = "824466b4822c41b1e3db834f0859519182a42b81887c8cb05f33f29c96a55216"
PAPER5_SHA256 = "42236038cc0de4968e64503c66ad729134ed8ffd2cca87e462324673eacb9136"


def test_int_and_float_hash_alike_and_key_order_does_not_matter() -> None:
    as_ints = json.loads(json.dumps(GOOD))
    as_floats = json.loads(json.dumps(GOOD))
    for t in as_floats["targets"]:
        t["position"] = [float(c) for c in t["position"]]
        t["data"] = float(t["data"])
    as_floats["max_steps"] = 100.0
    as_floats["bounds"] = [[0.0, 10.0], [0.0, 10.0]]
    as_floats["agents"][0]["start"] = [0.0, 1.0]
    a, b = parse_scenario(as_ints), parse_scenario(as_floats)
    assert canonical_json(a) == canonical_json(b)
    assert scenario_sha256(a) == scenario_sha256(b)
    reordered = json.loads(json.dumps(GOOD, sort_keys=True))
    reordered = dict(reversed(list(reordered.items())))
    assert scenario_sha256(parse_scenario(reordered)) == scenario_sha256(a)
    assert scenario_sha256(parse_scenario(json.dumps(GOOD, indent=4))) == scenario_sha256(a)
    # A real change changes the hash.
    assert scenario_sha256(parse_scenario(changed("targets.0.data", 5.5))) != scenario_sha256(a)
    assert scenario_sha256(parse_scenario(changed("name", "other"))) != scenario_sha256(a)


def test_canonical_json_round_trips() -> None:
    for sc in PRESETS.values():
        assert parse_scenario(canonical_json(sc)) == sc
