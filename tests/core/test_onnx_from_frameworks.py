"""ONNX graphs exported from JAX (jax2onnx: plain functions and flax.nnx) and TensorFlow/Keras
(tf2onnx), kept as fixtures in onnx_fixtures/ (written by benchmarks/onnx_from_jax.py and
onnx_from_tf.py; neither framework is needed here): the importer accepts each, its tensors are
the model's weights bit for bit, its outputs are the framework's on the probe observations, and
it scores exactly what the bundle of those weights scores. jax2onnx writes `W.T` of a jnp
weight as a Transpose node of the constant, which is folded as data; a Transpose on the
observation's path is refused by name, and so is Keras's Normalization layer as tf2onnx
exports it (its constants left as graph inputs)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from harvest_cli.main import main
from harvest_core.errors import BundleError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import PolicyManifest, encode_bundle, load_bundle, read_bundle
from harvest_core.policies.network import PolicyNetwork
from harvest_core.policies.onnx_import import onnx_bundle
from harvest_core.sim.scenario import Scenario, load_scenario

FIXTURES = Path(__file__).parent / "onnx_fixtures"
# fixture: (preset, action head, exporter, the operators it wrote)
CASES = {
    "jax-lattice-relu": ("paper-4-targets", "lattice", "jax2onnx", ["Sub", "Div", "Gemm", "Add", "Relu"]),
    "jax-transpose-tanh": ("paper-4-targets", "polar_clip", "jax2onnx", ["Transpose", "Gemm", "Add", "Tanh"]),
    "flax-nnx-tanh": ("paper-5-targets", "polar_clip", "jax2onnx", ["Gemm", "Tanh"]),
    "keras-lattice-relu": ("paper-4-targets", "lattice", "tf2onnx", ["MatMul", "Add", "Relu"]),
    "keras-tanh": ("paper-5-targets", "polar_clip", "tf2onnx", ["MatMul", "Add", "Tanh"]),
}


def short(preset: str) -> Scenario:
    base = load_scenario(f"preset:{preset}").model_dump()
    return Scenario.model_validate({**base, "name": f"short-{preset}", "max_steps": 15})


def fixture(name: str) -> tuple[bytes, dict[str, np.ndarray]]:
    with np.load(FIXTURES / f"{name}.npz") as arrays:
        return (FIXTURES / f"{name}.onnx").read_bytes(), {k: arrays[k] for k in arrays.files}


def weights_bundle(arrays: dict[str, np.ndarray]):
    """The bundle of the model's own weights, built without ONNX."""
    manifest = PolicyManifest(format_version=1, **json.loads(str(arrays["manifest"])))
    tensors = {k: torch.from_numpy(v) for k, v in arrays.items() if k.startswith(("actor.", "obs_"))}
    return read_bundle(encode_bundle(manifest, tensors, dtype=torch.float32))


@pytest.mark.parametrize("name", list(CASES))
def test_exported_graph_is_the_models_network_and_scores_what_its_bundle_scores(name: str) -> None:
    import onnx

    preset, head, producer, ops = CASES[name]
    data, arrays = fixture(name)
    assert set(ops) == {n.op_type for n in onnx.load_from_string(data).graph.node}
    assert onnx.load_from_string(data).producer_name == producer
    scenario = short(preset)
    bundle, _ = onnx_bundle(data, scenario=scenario, action_head=head)
    reference = weights_bundle(arrays)
    assert bundle.manifest == reference.manifest
    assert set(bundle.tensors) == set(reference.tensors)
    for key, value in reference.tensors.items():
        assert torch.equal(bundle.tensors[key], value), key
    # The framework's own outputs (float32, its own order of sums) on the probes.
    out = PolicyNetwork.from_bundle(bundle).mean_output(torch.from_numpy(arrays["probe_obs"]).double())
    np.testing.assert_allclose(out.detach().numpy(), arrays["probe_out"], rtol=0, atol=2e-6)
    kwargs = {"attacks": ["uniform", "pgd"], "epsilons": [0.05], "episodes": 2}
    assert evaluate(scenario, bundle, **kwargs)["conditions"] == evaluate(scenario, reference, **kwargs)["conditions"]


def test_cli_imports_the_jax_q_network_as_a_lattice_bundle(tmp_path, capsys) -> None:
    out = tmp_path / "q.safetensors"
    argv = ["policy", "import", "--from", "onnx", str(FIXTURES / "jax-lattice-relu.onnx")]
    code = main([*argv, "--scenario", "preset:paper-4-targets", "--action-head", "lattice", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    _, arrays = fixture("jax-lattice-relu")
    bundle = load_bundle(out)
    assert bundle.manifest.action_head == "lattice" and bundle.manifest.output_dim == 125
    assert torch.equal(bundle.tensors["actor.2.weight"], torch.from_numpy(arrays["actor.2.weight"]))


def _transpose_graph(on_input: bool, perm: list[int] | None = None) -> bytes:
    """MatMul by Transpose(w) (jax2onnx's form), or Transpose of the observation itself."""
    w = numpy_helper.from_array(np.ones((6, 10), dtype=np.float32), "w")
    attrs = {} if perm is None else {"perm": perm}
    if on_input:
        nodes = [
            helper.make_node("Transpose", ["x"], ["t"], name="tx", **attrs),
            helper.make_node("MatMul", ["t", "wt"], ["y"]),
        ]
        w = numpy_helper.from_array(np.ones((10, 6), dtype=np.float32), "wt")
    else:
        nodes = [
            helper.make_node("Transpose", ["w"], ["wt"], name="tw", **attrs),
            helper.make_node("MatMul", ["x", "wt"], ["y"]),
        ]
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 10])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 6])
    graph = helper.make_graph(nodes, "t", [x], [y], initializer=[w])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def test_transpose_is_folded_only_as_data() -> None:
    scenario = short("paper-4-targets")
    for perm in (None, [1, 0]):
        bundle, _ = onnx_bundle(_transpose_graph(on_input=False, perm=perm), scenario=scenario)
        assert bundle.tensors["actor.0.weight"].shape == (6, 10)
    for graph, expected in [
        (_transpose_graph(on_input=True), "Transpose 'tx' is accepted only of a constant"),
        (_transpose_graph(on_input=False, perm=[0, 0]), "Transpose 'tw' with perm [0, 0]: not a permutation"),
    ]:
        with pytest.raises(BundleError) as info:
            onnx_bundle(graph, scenario=scenario)
        assert expected in str(info.value) and "\n" not in str(info.value)


def test_keras_normalization_as_tf2onnx_exports_it_is_refused_in_one_line() -> None:
    data, _ = fixture("keras-normalization")
    with pytest.raises(BundleError) as info:
        onnx_bundle(data, scenario=short("paper-4-targets"))
    message = str(info.value)
    assert message.startswith("the graph has 3 inputs ('obs', ") and "\n" not in message
