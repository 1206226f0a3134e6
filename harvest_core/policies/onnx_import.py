"""ONNX graphs as SPEC §5 bundles (v3): the one converter behind `harvest policy import --from
onnx` and ONNX uploads to the service.

The file is read as data, never run: the protobuf is parsed with the `onnx` package
(`ModelProto.ParseFromString`, which neither checks nor loads anything else) and the graph is
matched, node by node, against the network a bundle computes,

    z = (x - shift) / scale;  h_{k+1} = act(W_k h_k + b_k);  o = W_L h_L + b_L,

from its one input to its one output. Accepted nodes: Gemm (transA 0, any transB, alpha,
beta), MatMul by a constant followed by an optional Add of a constant, Tanh or Relu (one kind
for every hidden layer), Sub and Div of the input by constants before the first layer (folded
into obs_shift / obs_scale), Identity, and the exporters' Flatten (axis 1) / Reshape to
[batch, n] of a [batch, n] tensor and Cast to float or double (torch's `x.to(dtype)`).
Constants are initializers, Constant nodes, and Identity, Cast or Transpose of a constant
(torch's exporter shares equal initializers through Identity; jax2onnx transposes a weight
with Transpose: both are data, folded at reading). Anything else
is refused with one line naming it, and so is any tensor kept in an external file: its path
is never opened (an uploaded path is an attack on the server's files).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from harvest_core.errors import BundleError
from harvest_core.policies.bundle import DEFAULT_MAX_BYTES, PolicyBundle, PolicyManifest, encode_bundle, read_bundle
from harvest_core.policies.imports import network_sizes
from harvest_core.policies.onnx_graph import (
    SHAPE_TYPES,
    OnnxGraph,
    check_cast,
    node_attributes,
    parse_model,
    refuse_external_data,
)
from harvest_core.sim.scenario import Scenario

if TYPE_CHECKING:
    pass

ACCEPTED = "Gemm, MatMul, Add, Sub, Div, Tanh, Relu, Identity, Flatten, Reshape, Cast to float, Transpose of a constant"
_ACTIVATIONS = {"Tanh": "tanh", "Relu": "relu"}


@dataclass
class _Network:
    """What the matched nodes amount to, built up along the chain."""

    shift: np.ndarray | None = None
    scale: np.ndarray | None = None
    layers: list[list[np.ndarray]] = field(default_factory=list)  # [W (out, in), b (out,)]
    activations: list[str] = field(default_factory=list)
    last: str = "input"  # "input", "linear" or "activation": what the current tensor is


def _operands(graph: OnnxGraph, node: Any, current: str) -> tuple[np.ndarray | None, ...]:
    """The node's inputs other than the chain's tensor, as constants (None where absent)."""
    others = [name for name in node.input if name != current]
    if list(node.input).count(current) != 1:
        raise BundleError(f"node {node.name or node.op_type!r} ({node.op_type}) uses the chain's tensor twice")
    values = []
    for name in others:
        if name == "":  # an omitted optional input
            values.append(None)
            continue
        value = graph.constant(name)
        if value is None:
            raise BundleError(f"node {node.name or node.op_type!r} ({node.op_type}): input {name!r} is not a constant")
        values.append(value)
    return tuple(values)


def _vector(value: np.ndarray, width: int, what: str) -> np.ndarray:
    """A constant broadcast along a [batch, width] tensor: a scalar, [width] or [1, width]."""
    if value.size == 1:
        return np.full(width, float(value.reshape(-1)[0]))
    if value.shape in ((width,), (1, width)):
        return value.reshape(width)
    raise BundleError(f"{what} has shape {list(value.shape)}; expected a scalar, [{width}] or [1, {width}]")


def _width(net: _Network, graph: OnnxGraph) -> int | None:
    return net.layers[-1][0].shape[0] if net.layers else graph.input_width


def _linear(net: _Network, weight: np.ndarray, bias: np.ndarray, node: Any) -> None:
    if net.last == "linear":
        raise BundleError(f"node {node.name or node.op_type!r}: two affine layers without an activation between them")
    if net.layers and weight.shape[1] != net.layers[-1][0].shape[0]:
        raise BundleError(
            f"node {node.name or node.op_type!r} takes {weight.shape[1]} inputs, the layer before gives "
            f"{net.layers[-1][0].shape[0]}"
        )
    net.layers.append([weight, bias])
    net.last = "linear"


def _match(graph: OnnxGraph, node: Any, current: str, net: _Network) -> None:
    """Fold one node into the network, or refuse it."""
    op, label = node.op_type, repr(node.name or node.op_type)
    if op in ("Identity", "Cast"):  # a float Cast: the exporters' x.to(dtype) of the network's input
        check_cast(node)
        return
    if op in ("Flatten", "Reshape"):
        _no_op_reshape(graph, node, current, net)
        return
    if op == "Gemm":
        attrs = node_attributes(node)
        if attrs.get("transA", 0):
            raise BundleError(f"Gemm {label} with transA=1 is not a layer applied to [batch, n] observations")
        b, *rest = _operands(graph, node, current)
        if node.input[0] != current or b is None or b.ndim != 2:
            raise BundleError(f"Gemm {label} must multiply the chain's tensor by a constant matrix")
        weight = (b if attrs.get("transB", 0) else b.T) * float(attrs.get("alpha", 1.0))
        c = rest[0] if rest else None
        bias = (
            np.zeros(weight.shape[0])
            if c is None
            else float(attrs.get("beta", 1.0)) * _vector(c, weight.shape[0], f"Gemm {label}'s C")
        )
        _linear(net, weight, bias, node)
        return
    if op == "MatMul":
        (b,) = _operands(graph, node, current)
        if node.input[0] != current or b is None or b.ndim != 2:
            raise BundleError(f"MatMul {label} must multiply the chain's tensor by a constant matrix")
        _linear(net, b.T.copy(), np.zeros(b.shape[1]), node)
        return
    if op == "Add" and net.last == "linear":
        (c,) = _operands(graph, node, current)
        layer = net.layers[-1]
        layer[1] = layer[1] + _vector(c, layer[0].shape[0], f"Add {label}'s constant")
        return
    if op in ("Sub", "Div") and not net.layers:
        (c,) = _operands(graph, node, current)
        if node.input[0] != current:
            raise BundleError(f"{op} {label} must take the constant from the input (x {'-' if op == 'Sub' else '/'} c)")
        width = graph.input_width or c.size
        c = _vector(c, width, f"{op} {label}'s constant")
        shift = np.zeros(width) if net.shift is None else net.shift
        scale = np.ones(width) if net.scale is None else net.scale
        if op == "Sub":  # (x - s) / k - c = (x - (s + c k)) / k
            shift = shift + c * scale
        else:
            if (c == 0).any():
                raise BundleError(f"Div {label} divides by zero")
            scale = scale * c
        net.shift, net.scale = shift, scale
        return
    if op in _ACTIVATIONS and net.last == "linear":
        net.activations.append(_ACTIVATIONS[op])
        net.last = "activation"
        return
    where = {
        "Add": "only right after an affine layer (its bias)",
        "Sub": "only on the input, before the first layer",
        "Div": "only on the input, before the first layer",
        "Tanh": "only right after an affine layer",
        "Relu": "only right after an affine layer",
        "Transpose": "only of a constant (a weight), not on the path from the input",
    }
    if op in where:
        raise BundleError(f"{op} {label} is accepted {where[op]}")
    raise BundleError(f"operator {op!r} (node {label}) is not supported; accepted: {ACCEPTED}")


def _no_op_reshape(graph: OnnxGraph, node: Any, current: str, net: _Network) -> None:
    label = repr(node.name or node.op_type)
    width = _width(net, graph)
    if node.op_type == "Flatten":
        if node_attributes(node).get("axis", 1) != 1:
            raise BundleError(f"Flatten {label} with axis != 1 changes a [batch, n] tensor")
        return
    shape_name = node.input[1] if len(node.input) > 1 else ""
    if node.input[0] != current or shape_name not in graph.constants:
        raise BundleError(f"Reshape {label} must reshape the chain's tensor to a constant shape")
    shape = graph.constant(shape_name, SHAPE_TYPES)
    assert shape is not None
    ok = shape.ndim == 1 and shape.size == 2 and shape[0] in (-1, 0, 1) and (width is None or shape[1] in (width, -1))
    if not ok:
        raise BundleError(f"Reshape {label} to {shape.tolist()} is not the identity on a [batch, n] tensor")


def onnx_bundle(
    data: bytes,
    *,
    action_head: str = "polar_clip",
    scenario: Scenario | None = None,
    filename: str = "model.onnx",
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> tuple[PolicyBundle, bytes]:
    """The SPEC §5 bundle (float32) that computes what the ONNX graph computes. M and T come
    from the widths (2M outputs, or 5^M for `lattice`; 2M + T inputs), checked against
    `scenario` when given. Raises BundleError with one line naming what does not fit."""
    model = parse_model(data, max_bytes)
    refuse_external_data(model)
    graph = OnnxGraph(model)
    net = _Network()
    current = graph.input.name
    for node in graph.chain():
        _match(graph, node, current, net)
        current = node.output[0]
    if not net.layers:
        raise BundleError("the graph has no affine layer (Gemm, or MatMul + Add)")
    if net.last != "linear":
        raise BundleError(
            f"the graph ends with {net.activations[-1].capitalize()} after its last affine layer; a bundle's output "
            "is the last layer's (for a squashed output use --action-head unit_squash on the graph without it)"
        )
    if len(set(net.activations)) > 1:
        raise BundleError(f"the hidden layers mix activations ({', '.join(net.activations)}); one kind is accepted")
    in_dim, out_dim = net.layers[0][0].shape[1], net.layers[-1][0].shape[0]
    if graph.input_width is not None and graph.input_width != in_dim:
        raise BundleError(f"the input is declared [batch, {graph.input_width}] but the first layer takes {in_dim}")
    n_agents, n_targets = network_sizes(in_dim, out_dim, action_head, scenario)
    tensors = {}
    for k, (w, b) in enumerate(net.layers):
        tensors[f"actor.{k}.weight"], tensors[f"actor.{k}.bias"] = w, b
    if net.shift is not None:
        tensors["obs_shift"] = net.shift
    if net.scale is not None:
        tensors["obs_scale"] = net.scale
    try:
        manifest = PolicyManifest(
            format_version=1,
            n_agents=n_agents,
            n_targets=n_targets,
            hidden=[w.shape[0] for w, _ in net.layers[:-1]],
            activation=net.activations[0] if net.activations else "tanh",
            action_head=action_head,
        )  # type: ignore[arg-type]
    except ValueError as exc:
        raise BundleError(
            f"cannot express this graph as a SPEC §5 bundle: {' '.join(str(exc).split())[:200]}"
        ) from None
    import torch

    origin = {
        "from": "onnx",
        "file": filename,
        "file_sha256": hashlib.sha256(data).hexdigest(),
        "producer": f"{model.producer_name} {model.producer_version}".strip(),
    }
    encoded = encode_bundle(
        manifest,
        {name: torch.from_numpy(np.ascontiguousarray(value)) for name, value in tensors.items()},
        dtype=torch.float32,
        metadata={"harvest.import": json.dumps(origin, sort_keys=True)},
    )
    return read_bundle(encoded, max_bytes=max(len(encoded), max_bytes)), encoded


def read_onnx_file(
    path: str | Path, *, action_head: str = "polar_clip", scenario: Scenario | None = None
) -> tuple[PolicyBundle, bytes]:
    """`onnx_bundle` of a file, its size checked before it is read."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > DEFAULT_MAX_BYTES:
            raise BundleError(f"ONNX file is {size} bytes, over the limit of {DEFAULT_MAX_BYTES}")
        data = path.read_bytes()
    except OSError as exc:
        raise BundleError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    return onnx_bundle(data, action_head=action_head, scenario=scenario, filename=path.name)


__all__ = ["ACCEPTED", "onnx_bundle", "read_onnx_file"]
