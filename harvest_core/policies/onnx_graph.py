"""An ONNX model read as data: the protobuf parsed (never executed), external data refused,
and its graph seen as constants plus one chain of nodes from the one input to the one output.

`harvest_core.policies.onnx_import` matches that chain against the network of a SPEC §5
bundle; this module knows nothing of bundles. Identity, Cast and Transpose of a constant are
folded into constants here (torch's exporter shares equal initializers through Identity;
jax2onnx writes a weight's `W.T` as Transpose): they are reorderings of data, not computation.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from harvest_core.errors import BundleError

if TYPE_CHECKING:
    import onnx

FLOAT_TYPES = (1, 11)  # TensorProto.FLOAT, DOUBLE
SHAPE_TYPES = (6, 7)  # INT32, INT64 (Reshape's target shape)


def parse_model(data: bytes, max_bytes: int) -> onnx.ModelProto:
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


def refuse_external_data(model: onnx.ModelProto) -> None:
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


def constant_array(tensor: onnx.TensorProto, types: tuple[int, ...]) -> np.ndarray:
    from onnx import numpy_helper

    if tensor.data_type not in types:
        raise BundleError(f"constant {tensor.name!r} has ONNX data type {tensor.data_type}; expected float or double")
    array = numpy_helper.to_array(tensor)
    if types == FLOAT_TYPES:
        array = array.astype(np.float64)
        if not np.isfinite(array).all():
            raise BundleError(f"constant {tensor.name!r} has non-finite values (NaN or inf)")
    return array


class OnnxGraph:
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
                check_cast(node)
                tensor = onnx.TensorProto()
                tensor.CopyFrom(self.constants[node.input[0]])
                tensor.name = node.output[0]
                self.constants[node.output[0]] = tensor
            elif node.op_type == "Transpose" and len(node.input) == 1 and node.input[0] in self.constants:
                # jax2onnx writes `x @ W.T` of a jnp weight as Transpose(W): a reordering of
                # data, folded here into a constant like the others.
                self.constants[node.output[0]] = transposed_constant(node, self.constants[node.input[0]])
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
        self.input_width = declared_width(self.input)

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

    def constant(self, name: str, types: tuple[int, ...] = FLOAT_TYPES) -> np.ndarray | None:
        return constant_array(self.constants[name], types) if name in self.constants else None


def transposed_constant(node: Any, tensor: onnx.TensorProto) -> onnx.TensorProto:
    """The constant Transpose(tensor) computes (perm, or the reversed axes by default)."""
    from onnx import numpy_helper

    array = numpy_helper.to_array(tensor)
    perm = list(node_attributes(node).get("perm", range(array.ndim - 1, -1, -1)))
    if sorted(perm) != list(range(array.ndim)):
        raise BundleError(
            f"Transpose {node.name or node.op_type!r} with perm {perm}: not a permutation of {array.ndim} axes"
        )
    return numpy_helper.from_array(np.ascontiguousarray(array.transpose(perm)), node.output[0])


def check_cast(node: Any) -> None:
    """A Cast is accepted to float or double only: a change of precision, not of value."""
    if node.op_type == "Cast" and node_attributes(node).get("to") not in FLOAT_TYPES:
        raise BundleError(
            f"Cast {node.name or node.op_type!r} to ONNX type {node_attributes(node).get('to')}: only float casts"
        )


def declared_width(value_info: Any) -> int | None:
    """n of a declared [batch, n] (or [n]) input; None when not static. Other ranks are refused."""
    dims = value_info.type.tensor_type.shape.dim
    if not value_info.type.tensor_type.HasField("shape"):
        return None
    if len(dims) not in (1, 2):
        raise BundleError(f"the input {value_info.name!r} has rank {len(dims)}; a [batch, n] observation is accepted")
    last = dims[-1]
    return int(last.dim_value) if last.HasField("dim_value") else None


def node_attributes(node: Any) -> dict[str, Any]:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}
