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
from harvest_core.sim.scenario import Scenario

if TYPE_CHECKING:
    import onnx

ACCEPTED = "Gemm, MatMul, Add, Sub, Div, Tanh, Relu, Identity, Flatten, Reshape, Cast to float, Transpose of a constant"
_ACTIVATIONS = {"Tanh": "tanh", "Relu": "relu"}
_FLOAT_TYPES = (1, 11)  # TensorProto.FLOAT, DOUBLE
_SHAPE_TYPES = (6, 7)  # INT32, INT64 (Reshape's target shape)


@dataclass
class _Network:
    """What the matched nodes amount to, built up along the chain."""

    shift: np.ndarray | None = None
    scale: np.ndarray | None = None
    layers: list[list[np.ndarray]] = field(default_factory=list)  # [W (out, in), b (out,)]
    activations: list[str] = field(default_factory=list)
    last: str = "input"  # "input", "linear" or "activation": what the current tensor is


def _parse(data: bytes, max_bytes: int) -> onnx.ModelProto:
    import onnx
    from google.protobuf.message import DecodeError

    if len(data) > max_bytes:
        raise BundleError(f"ONNX file is {len(data)} bytes, over the limit of {max_bytes}")
    model = onnx.ModelProto()
    try:
        model.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise BundleError(f"not an ONNX model: the file is not a protobuf ModelProto ({exc})") from None
    # A protobuf parser accepts many byte strings (an empty one, a lucky prefix): an ONNX
    # model has an IR version and a graph with at least one node.
    if model.ir_version <= 0 or not model.HasField("graph") or not model.graph.node:
        raise BundleError("not an ONNX model: no IR version or no graph nodes in the protobuf")
    return model


def _refuse_external(model: onnx.ModelProto) -> None:
    """Every tensor of the model must be inside the file."""
    import onnx

    def tensors() -> Any:
        yield from model.graph.initializer
        for sparse in model.graph.sparse_initializer:
            yield sparse.values
        for node in model.graph.node:
            for attr in node.attribute:
                if attr.HasField("t"):
                    yield attr.t
                yield from attr.tensors
                if attr.HasField("g") or attr.graphs:
                    raise BundleError(
                        f"node {node.name or node.op_type!r} ({node.op_type}) has a subgraph: not accepted"
                    )

    for tensor in tensors():
        if tensor.data_location == onnx.TensorProto.EXTERNAL or len(tensor.external_data):
            where = next((e.value for e in tensor.external_data if e.key == "location"), "?")
            raise BundleError(
                f"tensor {tensor.name!r} is stored in an external file ({where!r}): external data is refused and never "
                "opened; export with all tensors inside the .onnx file"
            )


def _array(tensor: onnx.TensorProto, types: tuple[int, ...]) -> np.ndarray:
    from onnx import numpy_helper

    if tensor.data_type not in types:
        raise BundleError(f"constant {tensor.name!r} has ONNX data type {tensor.data_type}; expected float or double")
    array = numpy_helper.to_array(tensor)
    if types == _FLOAT_TYPES:
        array = array.astype(np.float64)
        if not np.isfinite(array).all():
            raise BundleError(f"constant {tensor.name!r} has non-finite values (NaN or inf)")
    return array


class _Graph:
    """The model's graph as a chain: constants by name, and each tensor's consumers."""

    def __init__(self, model: onnx.ModelProto):
        import onnx
        from onnx import helper

        graph = model.graph
        self.constants: dict[str, onnx.TensorProto] = {t.name: t for t in graph.initializer}
        self.nodes = []
        for node in graph.node:
            if node.op_type == "Constant":
                attrs = {a.name: a for a in node.attribute}
                if "value" not in attrs or len(node.output) != 1:
                    raise BundleError(f"Constant node {node.name!r} without a tensor 'value': not accepted")
                tensor = helper.get_attribute_value(attrs["value"])
                tensor.name = node.output[0]
                self.constants[node.output[0]] = tensor
            elif node.op_type in ("Identity", "Cast") and len(node.input) == 1 and node.input[0] in self.constants:
                # An alias of a constant (the exporter shares equal initializers this way), or
                # a float cast of one: still a constant.
                _check_cast(node)
                tensor = onnx.TensorProto()
                tensor.CopyFrom(self.constants[node.input[0]])
                tensor.name = node.output[0]
                self.constants[node.output[0]] = tensor
            elif node.op_type == "Transpose" and len(node.input) == 1 and node.input[0] in self.constants:
                # jax2onnx writes `x @ W.T` of a jnp weight as Transpose(W): a reordering of
                # data, folded here into a constant like the others.
                self.constants[node.output[0]] = _transposed(node, self.constants[node.input[0]])
            else:
                self.nodes.append(node)
        inputs = [i for i in graph.input if i.name not in self.constants]
        if len(inputs) != 1:
            names = ", ".join(repr(i.name) for i in inputs) or "none"
            raise BundleError(f"the graph has {len(inputs)} inputs ({names}); one observation input is accepted")
        if len(graph.output) != 1:
            names = ", ".join(repr(o.name) for o in graph.output)
            raise BundleError(f"the graph has {len(graph.output)} outputs ({names}); one output o is accepted")
        self.input, self.output = inputs[0], graph.output[0].name
        self.input_width = _declared_width(self.input)

    def chain(self) -> list[Any]:
        """The nodes from the input to the output, each consuming the one before's output."""
        order, current, seen = [], self.input.name, set()
        while current != self.output:
            users = [n for n in self.nodes if current in n.input]
            if len(users) != 1:
                what = "is not used by any node" if not users else f"is used by {len(users)} nodes"
                raise BundleError(
                    f"tensor {current!r} {what}: the graph must be one chain from its input to its output"
                )
            node = users[0]
            if id(node) in seen or len(node.output) != 1:
                raise BundleError(f"node {node.name or node.op_type!r} ({node.op_type}) is not a one-output link")
            seen.add(id(node))
            order.append(node)
            current = node.output[0]
        extra = [n for n in self.nodes if id(n) not in seen]
        if extra:
            node = extra[0]
            raise BundleError(f"node {node.name or node.op_type!r} ({node.op_type}) is off the input-output chain")
        return order

    def constant(self, name: str, types: tuple[int, ...] = _FLOAT_TYPES) -> np.ndarray | None:
        return _array(self.constants[name], types) if name in self.constants else None


def _transposed(node: Any, tensor: onnx.TensorProto) -> onnx.TensorProto:
    """The constant Transpose(tensor) computes (perm, or the reversed axes by default)."""
    from onnx import numpy_helper

    array = numpy_helper.to_array(tensor)
    perm = list(_attrs(node).get("perm", range(array.ndim - 1, -1, -1)))
    if sorted(perm) != list(range(array.ndim)):
        raise BundleError(
            f"Transpose {node.name or node.op_type!r} with perm {perm}: not a permutation of {array.ndim} axes"
        )
    return numpy_helper.from_array(np.ascontiguousarray(array.transpose(perm)), node.output[0])


def _check_cast(node: Any) -> None:
    """A Cast is accepted to float or double only: a change of precision, not of value."""
    if node.op_type == "Cast" and _attrs(node).get("to") not in _FLOAT_TYPES:
        raise BundleError(f"Cast {node.name or node.op_type!r} to ONNX type {_attrs(node).get('to')}: only float casts")


def _declared_width(value_info: Any) -> int | None:
    """n of a declared [batch, n] (or [n]) input; None when not static. Other ranks are refused."""
    dims = value_info.type.tensor_type.shape.dim
    if not value_info.type.tensor_type.HasField("shape"):
        return None
    if len(dims) not in (1, 2):
        raise BundleError(f"the input {value_info.name!r} has rank {len(dims)}; a [batch, n] observation is accepted")
    last = dims[-1]
    return int(last.dim_value) if last.HasField("dim_value") else None


def _attrs(node: Any) -> dict[str, Any]:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _operands(graph: _Graph, node: Any, current: str) -> tuple[np.ndarray | None, ...]:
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


def _width(net: _Network, graph: _Graph) -> int | None:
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


def _match(graph: _Graph, node: Any, current: str, net: _Network) -> None:
    """Fold one node into the network, or refuse it."""
    op, label = node.op_type, repr(node.name or node.op_type)
    if op in ("Identity", "Cast"):  # a float Cast: the exporters' x.to(dtype) of the network's input
        _check_cast(node)
        return
    if op in ("Flatten", "Reshape"):
        _no_op_reshape(graph, node, current, net)
        return
    if op == "Gemm":
        attrs = _attrs(node)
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


def _no_op_reshape(graph: _Graph, node: Any, current: str, net: _Network) -> None:
    label = repr(node.name or node.op_type)
    width = _width(net, graph)
    if node.op_type == "Flatten":
        if _attrs(node).get("axis", 1) != 1:
            raise BundleError(f"Flatten {label} with axis != 1 changes a [batch, n] tensor")
        return
    shape_name = node.input[1] if len(node.input) > 1 else ""
    if node.input[0] != current or shape_name not in graph.constants:
        raise BundleError(f"Reshape {label} must reshape the chain's tensor to a constant shape")
    shape = graph.constant(shape_name, _SHAPE_TYPES)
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
    model = _parse(data, max_bytes)
    _refuse_external(model)
    graph = _Graph(model)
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
