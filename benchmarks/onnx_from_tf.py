"""ONNX graphs exported from TensorFlow/Keras (tf2onnx), written as test fixtures of
tests/core/test_onnx_from_frameworks.py beside benchmarks/onnx_from_jax.py's. Not run by the
tests: TensorFlow is not a dependency of the project. Run it in a separate virtual environment:

    python -m venv /tmp/tfenv && /tmp/tfenv/bin/pip install tensorflow-cpu tf2onnx
    /tmp/tfenv/bin/python benchmarks/onnx_from_tf.py --out tests/core/onnx_fixtures

(the fixtures in the repository were written by tensorflow-cpu 2.22.0, keras 3.16.0, tf2onnx
1.17.0, numpy 2.4.6). `tf2onnx.convert.from_keras` fails on a Keras 3 model (a KeyError on the
output's name), so each model is exported through `tf.function` and
`tf2onnx.convert.from_function`, which is what works with Keras 3:

- `keras-lattice-relu`: Dense(32, relu), Dense(125), 10 inputs (a Q-network on
  paper-4-targets): MatMul + Add, Relu;
- `keras-tanh`: Dense(16, tanh) x 2, Dense(6), 11 inputs (a polar policy on paper-5-targets);
- `keras-normalization`: a `keras.layers.Normalization` before a Dense(6): TensorFlow folds its
  division into a multiplication by the reciprocal (`Mul`) and tf2onnx leaves its mean and
  variance as two more graph inputs, so this graph is not accepted (the test checks the one-line
  refusal).

Beside each FILE.onnx, FILE.npz holds the Dense weights as a bundle stores them
(`actor.{k}.weight` [out, in], `actor.{k}.bias`, float32), probe observations `probe_obs`,
Keras's outputs on them `probe_out`, and the manifest fields as JSON in `manifest`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def build(out: Path) -> list[str]:
    """Export the models into `out`; returns the names written."""
    import tensorflow as tf
    import tf2onnx

    out.mkdir(parents=True, exist_ok=True)
    tf.keras.utils.set_random_seed(23)  # Keras's initial weights
    rng = np.random.default_rng(23)
    written = []

    def export(name: str, model, obs_dim: int, manifest: dict, n_agents: int, n_targets: int) -> None:
        dense = [layer for layer in model.layers if isinstance(layer, tf.keras.layers.Dense)]
        for layer in dense:  # Keras starts biases at zero, which tf2onnx would fold away
            w, b = layer.get_weights()
            layer.set_weights([w, (0.1 * rng.standard_normal(b.shape)).astype(np.float32)])
        spec = (tf.TensorSpec((None, obs_dim), tf.float32, name="obs"),)
        proto, _ = tf2onnx.convert.from_function(tf.function(lambda x: model(x)), input_signature=spec, opset=17)
        (out / f"{name}.onnx").write_bytes(proto.SerializeToString())
        probe = np.concatenate(
            [rng.uniform(0, 10, (32, 2 * n_agents)), rng.uniform(0, 6, (32, n_targets))], axis=1
        ).astype(np.float32)
        arrays = {}
        for k, layer in enumerate(dense):
            w, b = layer.get_weights()
            arrays[f"actor.{k}.weight"], arrays[f"actor.{k}.bias"] = np.ascontiguousarray(w.T), b
        np.savez(
            out / f"{name}.npz",
            probe_obs=probe,
            probe_out=np.asarray(model(probe), dtype=np.float32),
            manifest=np.array(json.dumps(manifest)),
            **arrays,
        )
        written.append(name)

    layers = tf.keras.layers
    q = tf.keras.Sequential([tf.keras.Input((10,)), layers.Dense(32, activation="relu"), layers.Dense(125)])
    manifest = {"n_agents": 3, "n_targets": 4, "hidden": [32], "activation": "relu", "action_head": "lattice"}
    export("keras-lattice-relu", q, 10, manifest, 3, 4)

    polar = tf.keras.Sequential(
        [
            tf.keras.Input((11,)),
            layers.Dense(16, activation="tanh"),
            layers.Dense(16, activation="tanh"),
            layers.Dense(6),
        ]
    )
    manifest = {"n_agents": 3, "n_targets": 5, "hidden": [16, 16], "activation": "tanh", "action_head": "polar_clip"}
    export("keras-tanh", polar, 11, manifest, 3, 5)

    norm = layers.Normalization(mean=rng.uniform(0, 5, 10), variance=rng.uniform(1, 4, 10))
    normed = tf.keras.Sequential([tf.keras.Input((10,)), norm, layers.Dense(6)])
    manifest = {"n_agents": 3, "n_targets": 4, "hidden": [], "activation": "tanh", "action_head": "polar_clip"}
    export("keras-normalization", normed, 10, manifest, 3, 4)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("tests/core/onnx_fixtures"))
    args = parser.parse_args()
    for name in build(args.out):
        print(args.out / f"{name}.onnx")


if __name__ == "__main__":
    main()
