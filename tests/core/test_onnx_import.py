"""ONNX graphs as bundles (SPEC v3 §5): graphs exported by torch.onnx.export from the project's own
networks (Gemm style, and MatMul + Add) and built by hand score exactly what the equivalent
bundle scores; every refusal (other operators, external data, widths, inputs, size, not a
protobuf) is one line naming what was found, in the library and on the command line."""

from __future__ import annotations

import io

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from harvest_cli.main import main
from harvest_core.errors import BundleError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import PolicyNetwork, init_network
from harvest_core.policies.onnx_import import onnx_bundle
from harvest_core.sim.scenario import Scenario, load_scenario


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    base = load_scenario("preset:paper-4-targets").model_dump()
    return Scenario.model_validate({**base, "name": "short4", "max_steps": 15})


class MeanOutput(torch.nn.Module):
    """What a bundle's network computes, as a module torch can export."""

    def __init__(self, net: PolicyNetwork):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.mean_output(x)


class MatMulStyle(torch.nn.Module):
    """The same network written as x @ W^T + b (exported as MatMul + Add, not Gemm)."""

    def __init__(self, net: PolicyNetwork):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = (x - self.net.obs_shift) / self.net.obs_scale
        layers = list(self.net.actor)
        for k, layer in enumerate(layers):
            h = h @ layer.weight.t() + layer.bias
            if k < len(layers) - 1:
                h = torch.relu(h)
        return h


def exported(module: torch.nn.Module, obs_dim: int) -> bytes:
    buf = io.BytesIO()
    torch.onnx.export(
        module.eval(),
        (torch.zeros(1, obs_dim),),
        buf,
        dynamo=False,  # the TorchScript exporter: offline, no onnxscript needed
        input_names=["obs"],
        output_names=["out"],
        dynamic_axes={"obs": {0: "batch"}},
    )
    return buf.getvalue()


def moving_network(scenario: Scenario, head: str, activation: str) -> PolicyNetwork:
    net = init_network(scenario, hidden=(16, 16), activation=activation, action_head=head, seed=2)
    with torch.no_grad():
        net.actor[-1].weight.mul_(200.0)
        if head == "polar_clip":
            net.actor[-1].bias[0::2] = 0.7
    return net.float()


def same_scores(scenario: Scenario, a, b) -> None:
    """Two bundles score the same report, condition by condition (hashes aside)."""
    kwargs = {"attacks": ["uniform"], "epsilons": [0.05], "episodes": 3}
    ra, rb = evaluate(scenario, a, **kwargs), evaluate(scenario, b, **kwargs)
    assert ra["conditions"] == rb["conditions"]


def test_torch_exported_gemm_graph_scores_what_the_bundle_scores(scenario) -> None:
    net = moving_network(scenario, "polar_clip", "tanh")
    data = exported(MeanOutput(net), scenario.obs_dim)
    ops = [n.op_type for n in onnx.load_from_string(data).graph.node]
    assert "Gemm" in ops and "Sub" in ops and "Div" in ops
    bundle, _ = onnx_bundle(data, scenario=scenario)
    reference, _ = net.to_bundle()
    assert bundle.manifest == reference.manifest
    for name, value in reference.tensors.items():
        assert torch.equal(bundle.tensors[name], value), name
    same_scores(scenario, bundle, reference)


def test_torch_exported_matmul_add_graph_as_a_lattice_bundle(scenario) -> None:
    net = moving_network(scenario, "lattice", "relu")
    data = exported(MatMulStyle(net), scenario.obs_dim)
    ops = [n.op_type for n in onnx.load_from_string(data).graph.node]
    assert "MatMul" in ops and "Add" in ops and "Gemm" not in ops
    bundle, _ = onnx_bundle(data, scenario=scenario, action_head="lattice")
    reference, _ = net.to_bundle()
    assert bundle.manifest.output_dim == 125
    same_scores(scenario, bundle, reference)


def graph_model(nodes, inputs, outputs, initializers, opset: int = 17) -> bytes:
    graph = helper.make_graph(nodes, "hand", inputs, outputs, initializer=initializers)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)]).SerializeToString()


def const(name: str, value: np.ndarray) -> TensorProto:
    return numpy_helper.from_array(np.asarray(value, dtype=np.float32), name)


def obs_input(width: int, name: str = "x"):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", width])


def hand_built(scenario: Scenario, rng: np.random.Generator, last_op: str = "Gemm") -> tuple[bytes, dict]:
    """Reshape, Sub, Div, Flatten, MatMul + Add, Relu, Identity, Gemm (transB 0, alpha, beta)."""
    d, h, o = scenario.obs_dim, 12, 2 * scenario.n_agents
    p = {
        "shift": rng.normal(size=d),
        "scale": rng.uniform(0.5, 2.0, size=d),
        "w0": rng.normal(size=(d, h)),
        "b0": rng.normal(size=h),
        "w1": rng.normal(size=(h, o)),
        "b1": rng.normal(size=o),
    }
    nodes = [
        helper.make_node("Reshape", ["x", "shape"], ["r"]),
        helper.make_node("Sub", ["r", "shift"], ["s"]),
        helper.make_node("Div", ["s", "scale"], ["z"]),
        helper.make_node("Flatten", ["z"], ["f"], axis=1),
        helper.make_node("MatMul", ["f", "w0"], ["m"]),
        helper.make_node("Add", ["b0", "m"], ["a"]),
        helper.make_node("Relu", ["a"], ["h"]),
        helper.make_node("Identity", ["h"], ["i"]),
        helper.make_node("Gemm", ["i", "w1", "b1"], ["y"], alpha=2.0, beta=0.5),
    ]
    inits = [const(k, v) for k, v in p.items()] + [numpy_helper.from_array(np.array([-1, d], dtype=np.int64), "shape")]
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", o])
    return graph_model(nodes, [obs_input(d)], [out], inits), p


def test_hand_built_graph_computes_the_graph_semantics(scenario) -> None:
    rng = np.random.default_rng(0)
    data, p = hand_built(scenario, rng)
    bundle, _ = onnx_bundle(data, scenario=scenario)
    net = PolicyNetwork.from_bundle(bundle)
    x = rng.uniform(0, 10, size=(5, scenario.obs_dim))
    f32 = {k: v.astype(np.float32).astype(np.float64) for k, v in p.items()}
    z = (x - f32["shift"]) / f32["scale"]
    expected = 2.0 * np.maximum(z @ f32["w0"] + f32["b0"], 0.0) @ f32["w1"] + 0.5 * f32["b1"]
    got = net.mean_output(torch.from_numpy(x)).detach().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)


def refusal(data: bytes, scenario: Scenario, **kwargs) -> str:
    with pytest.raises(BundleError) as info:
        onnx_bundle(data, scenario=scenario, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_other_operators_are_refused_by_name(scenario) -> None:
    d = scenario.obs_dim
    w = const("w", np.ones((d, 6)))
    nodes = [helper.make_node("MatMul", ["x", "w"], ["m"]), helper.make_node("Softmax", ["m"], ["y"], name="sm")]
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 6])
    message = refusal(graph_model(nodes, [obs_input(d)], [out], [w]), scenario)
    assert "operator 'Softmax' (node 'sm') is not supported" in message


def test_external_data_is_refused_and_never_opened(scenario, tmp_path, monkeypatch) -> None:
    d = scenario.obs_dim
    w = const("w", np.ones((d, 6)))
    w.ClearField("raw_data")
    w.data_location = TensorProto.EXTERNAL
    entry = w.external_data.add()
    entry.key, entry.value = "location", str(tmp_path / "secret.bin")
    (tmp_path / "secret.bin").write_bytes(b"\0" * (4 * d * 6))
    opened = []
    real_open = open
    monkeypatch.setattr("builtins.open", lambda f, *a, **k: opened.append(f) or real_open(f, *a, **k))
    nodes = [helper.make_node("MatMul", ["x", "w"], ["y"])]
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 6])
    message = refusal(graph_model(nodes, [obs_input(d)], [out], [w]), scenario)
    assert "tensor 'w' is stored in an external file" in message and "secret.bin" in message
    assert not [f for f in opened if "secret" in str(f)]


def test_widths_that_do_not_fit_the_scenario_are_refused(scenario) -> None:
    d = scenario.obs_dim
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 6])
    wide_in = graph_model(
        [helper.make_node("MatMul", ["x", "w"], ["y"])], [obs_input(d + 1)], [out], [const("w", np.ones((d + 1, 6)))]
    )
    assert "(11 inputs, 6 outputs), scenario 'short4' has 3 and 4 (10 inputs" in refusal(wide_in, scenario)
    out8 = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 8])
    wide_out = graph_model(
        [helper.make_node("MatMul", ["x", "w"], ["y"])], [obs_input(d)], [out8], [const("w", np.ones((d, 8)))]
    )
    message = refusal(wide_out, scenario)
    assert "8 outputs" in message and "4 agents" in message
    assert "5^M outputs" in refusal(
        graph_model(
            [helper.make_node("MatMul", ["x", "w"], ["y"])], [obs_input(d)], [out], [const("w", np.ones((d, 6)))]
        ),
        scenario,
        action_head="lattice",
    )


def test_more_than_one_input_is_refused(scenario) -> None:
    d = scenario.obs_dim
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", d])
    nodes = [helper.make_node("Add", ["x", "x2"], ["y"])]
    message = refusal(graph_model(nodes, [obs_input(d), obs_input(d, "x2")], [out], []), scenario)
    assert message.startswith("the graph has 2 inputs ('x', 'x2')")


def test_size_limit_and_files_that_are_not_onnx(scenario) -> None:
    data, _ = hand_built(scenario, np.random.default_rng(1))
    assert "over the limit of 100" in refusal(data, scenario, max_bytes=100)
    for junk in (b"", b"\xff" * 64, init_network(scenario).to_bundle()[1]):
        assert refusal(junk, scenario).startswith("not an ONNX model"), junk[:8]


def test_cli_import_writes_the_bundle_and_refuses_in_one_line(scenario, tmp_path, capsys) -> None:
    net = moving_network(scenario, "polar_clip", "tanh")
    model = tmp_path / "policy.onnx"
    model.write_bytes(exported(MeanOutput(net), scenario.obs_dim))
    out = tmp_path / "p.safetensors"
    code = main(
        ["policy", "import", "--from", "onnx", str(model), "--scenario", "preset:paper-4-targets", "--out", str(out)]
    )
    assert code == 0 and out.exists()
    capsys.readouterr()
    code = main(
        [
            "policy",
            "import",
            "--from",
            "onnx",
            str(model),
            "--scenario",
            "preset:paper-5-targets",
            "--out",
            str(tmp_path / "q"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "(11 inputs" in err, err
    code = main(["policy", "import", "--from", "onnx", str(model), "--out", str(tmp_path / "r")])
    assert code == 2 and "--scenario" in capsys.readouterr().err
