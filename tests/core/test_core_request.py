"""The evaluation request (SPEC §9's fields as the core takes them): checked in one strict
pass before anything runs; each refusal is one line and carries the path of its field."""

from __future__ import annotations

import pytest

from harvest_core.errors import EvaluationError, ScenarioError, UnknownPreset, location
from harvest_core.evaluation.evaluate import check_request, evaluate
from harvest_core.sim.scenario import PRESETS, find_preset, parse_scenario


@pytest.mark.parametrize(
    ("request_", "loc", "type_", "message"),
    [
        (
            {"attacks": ["uniform", "telepathy"], "epsilons": [0.1]},
            ("attacks", 1),
            "value_error",
            "unknown attack 'telepathy'",
        ),
        (
            {"attacks": ["uniform", "uniform"], "epsilons": [0.1]},
            ("attacks", 1),
            "duplicate",
            "attacks[1]: 'uniform' is given twice",
        ),
        (
            {"attacks": ["uniform"], "epsilons": [0.1, 0.1]},
            ("epsilons", 1),
            "duplicate",
            "epsilons[1]: 0.1 is given twice",
        ),
        (
            {"attacks": ["uniform"], "epsilons": [0.1, float("nan")]},
            ("epsilons", 1),
            "value_error",
            "epsilons[1]: epsilon must be a finite number >= 0, got nan",
        ),
        (
            {"attacks": ["uniform"], "epsilons": [True]},
            ("epsilons", 0),
            "value_error",
            "epsilons[0]: epsilon must be a finite number >= 0, got True",
        ),
        ({"attacks": ["uniform"], "epsilons": []}, ("epsilons",), "value_error", "attacks need at least one epsilon"),
        ({"attacks": [], "epsilons": [0.1]}, ("epsilons",), "value_error", "epsilons given but no attack"),
        (
            {"attacks": ["uniform"], "epsilons": [0.1], "attack_settings": {"pgd": {}}},
            ("attack_settings", "pgd"),
            "value_error",
            "settings given for attacks not evaluated: pgd",
        ),
        (
            {"attacks": ["pgd"], "epsilons": [0.1], "attack_settings": {"pgd": {"steps": 0}}},
            ("attack_settings", "pgd", "steps"),
            "greater_than_equal",
            "settings of attack 'pgd': steps: Input should be greater than or equal to 1",
        ),
        (
            {"attacks": ["pgd"], "epsilons": [0.1], "attack_settings": {"pgd": 3}},
            ("attack_settings", "pgd"),
            "model_type",
            "settings of attack 'pgd': settings: Input should be a valid dictionary or instance of PgdSettings",
        ),
        (
            {"gate": {"min_completion_rate": 2}},
            ("gate", "min_completion_rate"),
            "less_than_equal",
            "invalid gate: min_completion_rate: Input should be less than or equal to 1",
        ),
        (
            {"gate": {"nonsense": 1}},
            ("gate", "nonsense"),
            "extra_forbidden",
            "invalid gate: nonsense: Extra inputs are not permitted (known fields: ",
        ),
        ({"gate": [1]}, ("gate",), "dict_type", "gate must be a JSON object with thresholds, got list"),
        ({"radius": {"attack": "none"}}, ("radius", "attack"), "value_error", "radius: attack 'none' has no radius"),
        ({"radius": {"attack": "telepathy"}}, ("radius", "attack"), "value_error", "unknown attack 'telepathy'"),
        (
            {"radius": {"attack": "pgd", "max_epsilon": -1}},
            ("radius", "max_epsilon"),
            "greater_than",
            "invalid radius: max_epsilon: Input should be greater than 0",
        ),
        # The gate's rules, from the same function (errors.settings_object): an unknown field
        # lists the known ones, anything but an object is refused as such.
        (
            {"radius": {"attack": "pgd", "tolerence": 0.01}},
            ("radius", "tolerence"),
            "extra_forbidden",
            "invalid radius: tolerence: Extra inputs are not permitted (known fields: attack, ",
        ),
        (
            {"radius": "pgd"},
            ("radius",),
            "dict_type",
            'radius must be a JSON object such as {"attack": "pgd"}, got str',
        ),
    ],
)
def test_each_refusal_carries_the_path_of_its_field(request_: dict, loc: tuple, type_: str, message: str) -> None:
    fields = {"attacks": [], "epsilons": []} | request_
    with pytest.raises(EvaluationError) as info:
        check_request(
            fields["attacks"],
            fields["epsilons"],
            fields.get("attack_settings"),
            fields.get("gate"),
            radius=fields.get("radius"),
        )
    assert (info.value.loc, info.value.type) == (loc, type_)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("settings", "gate", "radius", "loc", "type_"),
    [
        # JSON types as given: what a lax model would convert ("5" to 5, 1 to True, "0.1" to 0.1) is refused.
        ({"pgd": {"steps": "5"}}, None, None, ("attack_settings", "pgd", "steps"), "int_type"),
        ({"pgd": {"steps": 5.5}}, None, None, ("attack_settings", "pgd", "steps"), "int_type"),
        ({"pgd": {"steps": True}}, None, None, ("attack_settings", "pgd", "steps"), "int_type"),
        ({"pgd": {"random_start": "yes"}}, None, None, ("attack_settings", "pgd", "random_start"), "bool_type"),
        ({"uniform": {"support": 1}}, None, None, ("attack_settings", "uniform", "support"), "literal_error"),
        (None, {"max_degradation": "0.1"}, None, ("gate", "max_degradation"), "float_type"),
        (None, {"max_ect": True}, None, ("gate", "max_ect"), "float_type"),
        (None, {"use_ci_bound": 1}, None, ("gate", "use_ci_bound"), "bool_type"),
        (None, None, {"attack": "pgd", "max_epsilon": "0.1"}, ("radius", "max_epsilon"), "float_type"),
    ],
)
def test_the_models_are_strict(settings, gate, radius, loc: tuple, type_: str) -> None:
    attacks = ["pgd", "uniform"]
    with pytest.raises(EvaluationError) as info:
        check_request(attacks, [0.05], settings, gate, radius=radius)
    assert (info.value.loc, info.value.type) == (loc, type_)


def test_integers_are_numbers_and_defaults_fill_in() -> None:
    checked = check_request(["pgd"], [0, 1], {"pgd": {"step_size": 1}}, {"max_ect": 500})
    assert checked.settings["pgd"].step_size == 1.0 and checked.settings["pgd"].steps == 10
    # Only the thresholds given apply: no completion threshold was asked for.
    assert checked.gate is not None and checked.gate.max_ect == 500.0 and checked.gate.min_completion_rate is None
    assert [(c.attack, c.epsilon) for c in checked.conditions] == [("none", 0.0), ("pgd", 0.0), ("pgd", 1.0)]


def test_a_number_without_a_fraction_is_an_integer() -> None:
    """JSON Schema's integer (the OpenAPI document's) is any number without a fraction: 5.0 is 5
    in attack settings and the gate (schemathesis ST202 when it was refused)."""
    checked = check_request(["pgd"], [0.1], {"pgd": {"steps": 5.0}}, {"max_worse_conditions": 2.0}, baseline=True)
    assert checked.settings["pgd"].steps == 5 and isinstance(checked.settings["pgd"].steps, int)
    assert checked.gate is not None and checked.gate.max_worse_conditions == 2


def test_the_optimality_gap_needs_a_reference(moving_bundle) -> None:
    gate = {"max_optimality_gap": 0.1}
    with pytest.raises(EvaluationError, match="max_optimality_gap needs the report's reference") as info:
        check_request([], [], None, gate, reference=False)
    assert info.value.loc == ("gate", "max_optimality_gap")
    assert check_request([], [], None, gate, reference=True).gate.max_optimality_gap == 0.1
    assert check_request([], [], None, gate).gate is not None  # not known: not checked
    with pytest.raises(EvaluationError, match="max_optimality_gap needs the report's reference"):
        evaluate(PRESETS["paper-4-targets"], moving_bundle, episodes=1, gate=gate)


def test_epsilons_without_an_attack_are_refused(moving_bundle) -> None:
    with pytest.raises(EvaluationError, match="no attack"):
        evaluate(PRESETS["paper-4-targets"], moving_bundle, epsilons=[0.05], episodes=2)


def test_kl_without_log_std_is_refused_before_running(moving_bundle) -> None:
    assert "log_std" not in moving_bundle.tensors
    with pytest.raises(EvaluationError, match="log_std") as info:
        check_request(["pgd"], [0.05], {"pgd": {"divergence": "kl"}}, None, moving_bundle)
    assert info.value.loc == ()  # about the policy, not a field of the request
    checked = check_request(["pgd"], [0.05], {"pgd": {"divergence": "kl"}})  # without the bundle: not knowable
    with pytest.raises(EvaluationError, match="log_std"):
        checked.check_policy(moving_bundle)


@pytest.mark.parametrize(
    ("loc", "text"),
    [
        (("targets", 0, "k"), "targets[0].k"),
        (("body",), "body"),
        ((), ""),
        ((0, "x"), "[0].x"),
        (("a", "b", 2, 3), "a.b[2][3]"),
    ],
)
def test_one_rendering_of_a_location(loc: tuple, text: str) -> None:
    assert location(loc) == text


def test_a_scenario_error_carries_its_field() -> None:
    data = PRESETS["paper-4-targets"].model_dump(mode="json")
    data["targets"][1]["k"] = "0.7"
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data)
    assert (info.value.loc, info.value.type) == (("targets", 1, "k"), "float_type")
    assert str(info.value) == "invalid scenario: targets[1].k: Input should be a valid number"


def test_the_preset_lookup() -> None:
    assert find_preset("preset:paper-4-targets") is PRESETS["paper-4-targets"]
    assert find_preset("sc_0662a5efb83b45840d258a74") is None and find_preset("scenario.json") is None
    with pytest.raises(UnknownPreset) as info:
        find_preset("preset:" + "x" * 100)
    assert str(info.value) == f"unknown preset '{'x' * 61}...'; known: {', '.join(sorted(PRESETS))}"
