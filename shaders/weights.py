"""Encoder weights: the tensors a spec needs, checked before anything runs."""

from __future__ import annotations

import numpy as np

from shaders.spec import ConvLayer, EncoderSpec


def weight_names(index: int) -> tuple[str, str]:
    return f"layers.{index}.weight", f"layers.{index}.bias"


def expected_shapes(spec: EncoderSpec) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape for every conv layer: weight (out, in, k, k) and bias (out,)."""
    shapes: dict[str, tuple[int, ...]] = {}
    for g in spec.geometry():
        if isinstance(g.layer, ConvLayer):
            w, b = weight_names(g.index)
            k = g.layer.kernel
            shapes[w] = (g.out_channels, g.in_channels, k, k)
            shapes[b] = (g.out_channels,)
    return shapes


def check_weights(spec: EncoderSpec, weights: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Return the weights as float32 if they match `spec` exactly, else raise ValueError."""
    expected = expected_shapes(spec)
    missing = sorted(set(expected) - set(weights))
    extra = sorted(set(weights) - set(expected))
    if missing or extra:
        raise ValueError(f"weights do not match spec {spec.name!r}: missing {missing}, "
                         f"unexpected {extra}")
    out = {}
    for name, shape in expected.items():
        arr = np.asarray(weights[name])
        if arr.shape != shape:
            raise ValueError(f"weights[{name!r}] has shape {arr.shape}; spec {spec.name!r} "
                             f"needs {shape}")
        arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"weights[{name!r}] contains NaN or infinity")
        out[name] = arr
    return out


def random_weights(spec: EncoderSpec, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """He-style random weights with small biases, for tests and benchmarks."""
    out = {}
    for name, shape in expected_shapes(spec).items():
        if len(shape) == 4:
            fan_in = shape[1] * shape[2] * shape[3]
            out[name] = rng.normal(0, (2.0 / fan_in) ** 0.5, shape).astype(np.float32)
        else:
            out[name] = rng.normal(0.05, 0.05, shape).astype(np.float32)
    return out
