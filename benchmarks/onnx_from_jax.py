"""ONNX graphs exported from JAX (jax2onnx), written as the test fixtures of
tests/core/test_onnx_from_frameworks.py. Not run by the tests: JAX is not a dependency of the
project. Run it in a separate virtual environment:

    python -m venv /tmp/jaxenv && /tmp/jaxenv/bin/pip install jax jax2onnx flax onnx numpy
    /tmp/jaxenv/bin/python benchmarks/onnx_from_jax.py --out tests/core/onnx_fixtures

(the fixtures in the repository were written by jax 0.10.2, jaxlib 0.10.2, jax2onnx 0.17.1,
flax 0.12.8, numpy 2.4.6). Three MLPs of the SPEC §5 shape, each in the way a JAX user writes
one, since each way exports to a different graph:

- `jax-lattice-relu`: a function over numpy weights, the input normalised by (x - shift) /
  scale, ReLU, 10 -> 16 -> 16 -> 125 (a Q-network on paper-4-targets): Sub, Div, then Gemm
  with a scalar C and an Add of the bias per layer;
- `jax-transpose-tanh`: `h @ W.T + b` over jnp weights stored [out, in], tanh, 10 -> 16 -> 6:
  jax2onnx keeps `W.T` as a Transpose node of the constant;
- `flax-nnx-tanh`: a flax.nnx module of nnx.Linear layers, tanh, 11 -> 16 -> 16 -> 6 (a
  polar policy on paper-5-targets): Gemm with its bias.

Beside each FILE.onnx, FILE.npz holds the weights as a bundle stores them (`actor.{k}.weight`
[out, in], `actor.{k}.bias`, optional `obs_shift`, `obs_scale`, all float32), probe
observations `probe_obs` and JAX's outputs on them `probe_out` (float32), and the manifest
fields as JSON in `manifest`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _weights(rng: np.random.Generator, dims: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """[out, in] weights of fan-in scale and small biases, float32."""
    return [
        (
            (rng.standard_normal((o, i)) / np.sqrt(i)).astype(np.float32),
            (0.1 * rng.standard_normal(o)).astype(np.float32),
        )
        for i, o in zip(dims[:-1], dims[1:], strict=True)
    ]


def _probes(rng: np.random.Generator, n_agents: int, n_targets: int) -> np.ndarray:
    """Observations as the presets produce them: positions in [0, 10], collected data in [0, 6]."""
    return np.concatenate([rng.uniform(0, 10, (32, 2 * n_agents)), rng.uniform(0, 6, (32, n_targets))], axis=1).astype(
        np.float32
    )


def build(out: Path) -> list[str]:
    """Export the three models into `out`; returns the names written."""
    import jax
    import jax.numpy as jnp
    from flax import nnx
    from jax2onnx import to_onnx

    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(23)
    written = []

    def save(name: str, model, layers, probe_obs, probe_out, manifest, shift=None, scale=None) -> None:
        (out / f"{name}.onnx").write_bytes(model.SerializeToString())
        arrays = {}
        for k, (w, b) in enumerate(layers):
            arrays[f"actor.{k}.weight"], arrays[f"actor.{k}.bias"] = w, b
        if shift is not None:
            arrays["obs_shift"], arrays["obs_scale"] = shift, scale
        np.savez(
            out / f"{name}.npz",
            probe_obs=probe_obs,
            probe_out=np.asarray(probe_out, dtype=np.float32),
            manifest=np.array(json.dumps(manifest)),
            **arrays,
        )
        written.append(name)

    # 1. numpy weights closed over, input normalisation, ReLU, 125 Q-values.
    layers = _weights(rng, [10, 16, 16, 125])
    shift = np.array([5.0] * 6 + [0.0] * 4, dtype=np.float32)
    scale = np.array([5.0] * 6 + [5.0, 6.0, 3.0, 3.0], dtype=np.float32)

    def q_net(x):
        h = (x - shift) / scale
        for k, (w, b) in enumerate(layers):
            h = h @ w.T + b
            if k < len(layers) - 1:
                h = jax.nn.relu(h)
        return h

    obs = _probes(rng, 3, 4)
    model = to_onnx(q_net, [("B", 10)], input_names=["obs"], output_names=["q"])
    manifest = {"n_agents": 3, "n_targets": 4, "hidden": [16, 16], "activation": "relu", "action_head": "lattice"}
    save("jax-lattice-relu", model, layers, obs, jax.jit(q_net)(obs), manifest, shift, scale)

    # 2. jnp weights [out, in], transposed inside the function: a Transpose node.
    small = _weights(rng, [10, 16, 6])
    jw = [(jnp.asarray(w), jnp.asarray(b)) for w, b in small]

    def polar(x):
        h = jnp.tanh(x @ jw[0][0].T + jw[0][1])
        return h @ jw[1][0].T + jw[1][1]

    obs = _probes(rng, 3, 4)
    model = to_onnx(polar, [("B", 10)], input_names=["obs"], output_names=["o"])
    manifest = {"n_agents": 3, "n_targets": 4, "hidden": [16], "activation": "tanh", "action_head": "polar_clip"}
    save("jax-transpose-tanh", model, small, obs, jax.jit(polar)(obs), manifest)

    # 3. flax.nnx Linear layers (kernel [in, out]).
    class MLP(nnx.Module):
        def __init__(self, rngs: nnx.Rngs):
            self.l0 = nnx.Linear(11, 16, rngs=rngs)
            self.l1 = nnx.Linear(16, 16, rngs=rngs)
            self.l2 = nnx.Linear(16, 6, rngs=rngs)

        def __call__(self, x):
            return self.l2(jnp.tanh(self.l1(jnp.tanh(self.l0(x)))))

    net = MLP(nnx.Rngs(23))
    with_bias = [
        (np.asarray(layer.kernel[...]).T.copy(), np.asarray(layer.bias[...])) for layer in (net.l0, net.l1, net.l2)
    ]
    obs = _probes(rng, 3, 5)
    model = to_onnx(net, [("B", 11)], input_names=["obs"], output_names=["o"])
    manifest = {"n_agents": 3, "n_targets": 5, "hidden": [16, 16], "activation": "tanh", "action_head": "polar_clip"}
    save("flax-nnx-tanh", model, with_bias, obs, net(jnp.asarray(obs)), manifest)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("tests/core/onnx_fixtures"))
    args = parser.parse_args()
    for name in build(args.out):
        print(args.out / f"{name}.onnx")


if __name__ == "__main__":
    main()
