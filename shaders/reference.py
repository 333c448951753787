"""The numpy reference executor: the CPU fallback for devices without GL and the shader oracle.

It computes exactly the function `shaders.spec` defines, in float32, storing every layer's
output as RGBA8 bytes. It has the same interface as the device's GL executor
(`shaders.executor.Executor`).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from shaders.executor import check_observation
from shaders.preprocess import CropWindow, Preprocess, check_frame, preprocess_frame
from shaders.spec import CHANNELS_PER_TEXTURE, ConvLayer, EncoderSpec, PoolLayer
from shaders.tensorfile import tensors_from_bytes
from shaders.weights import check_weights, weight_names

if TYPE_CHECKING:
    from shaders.bundle import Bundle

_F255 = np.float32(255.0)
_HALF = np.float32(0.5)


def store_rgba8(z: np.ndarray) -> np.ndarray:
    """float32 values -> the bytes an RGBA8 texture stores: floor(clamp(z, 0, 1) * 255 + 0.5)."""
    z = np.clip(z, np.float32(0.0), np.float32(1.0))
    return np.floor(z * _F255 + _HALF).astype(np.uint8)


def bytes_to_unit(b: np.ndarray) -> np.ndarray:
    """uint8 texel bytes -> the float32 values a shader samples, byte / 255."""
    return b.astype(np.float32) / _F255


def conv_layer(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, layer: ConvLayer) -> np.ndarray:
    """One conv layer on (C, H, W) float32 stored values; returns (O, H', W') uint8 bytes."""
    _, h, w = x.shape
    k, s = layer.kernel, layer.stride
    oh, ow = layer.output_size(h), layer.output_size(w)
    top, left = layer.pad_before(h), layer.pad_before(w)
    bottom = max((oh - 1) * s + k - h - top, 0)
    right = max((ow - 1) * s + k - w - left, 0)
    xp = np.pad(x, ((0, 0), (top, bottom), (left, right)))
    # One (O x C) @ (C x H'W') product per tap: far cheaper than an im2col copy for small C.
    y = np.zeros((weight.shape[0], oh * ow), dtype=np.float32)
    for dy in range(k):
        for dx in range(k):
            tap = xp[:, dy: dy + (oh - 1) * s + 1: s, dx: dx + (ow - 1) * s + 1: s]
            y += weight[:, :, dy, dx] @ tap.reshape(tap.shape[0], -1)
    y = y.reshape(-1, oh, ow) + bias[:, None, None]
    z = np.float32(layer.scale) * y
    if layer.activation == "clamp":
        z = _HALF + z
    return store_rgba8(z.astype(np.float32))


def pool_layer(b: np.ndarray, layer: PoolLayer) -> np.ndarray:
    """One pooling layer on (C, H, W) uint8 bytes, in integer arithmetic."""
    c, h, w = b.shape
    k = layer.kernel
    oh, ow = h // k, w // k
    v = b[:, : oh * k, : ow * k].reshape(c, oh, k, ow, k)
    if layer.mode == "max":
        return v.max(axis=(2, 4))
    n = k * k
    total = v.astype(np.int32).sum(axis=(2, 4))
    return ((total + n // 2) // n).astype(np.uint8)


def stack_to_channels(stack: np.ndarray, frame_stack: int) -> np.ndarray:
    """(H, W, 3*S) uint8 observation -> (4*S, H, W) uint8 with a zero alpha after each RGB."""
    h, w, c = stack.shape
    out = np.zeros((frame_stack, CHANNELS_PER_TEXTURE, h, w), dtype=np.uint8)
    out[:, :3] = stack.reshape(h, w, frame_stack, 3).transpose(2, 3, 0, 1)
    return out.reshape(frame_stack * CHANNELS_PER_TEXTURE, h, w)


class NumpyExecutor:
    """Runs an encoder spec on the CPU with numpy; the explicit fallback of the GL executor.

    `encode_stack` takes an already preprocessed observation (H, W, 3*S) uint8, as training sees
    it; `push_frame` takes one captured RGBA8 frame of any size, preprocesses it, keeps the last
    S frames (the first frame after `reset` fills the whole stack) and encodes the stack.
    `preprocess` is the bundle's filter and task crop (nearest, whole frame by default).
    """

    name = "numpy"

    def __init__(self, spec: EncoderSpec, weights: dict[str, np.ndarray],
                 preprocess: Preprocess | None = None) -> None:
        spec.validate()
        self.spec = spec
        self.preprocess = preprocess or Preprocess()
        self.weights = check_weights(spec, weights)
        self._frames: deque[np.ndarray] = deque(maxlen=spec.frame_stack)

    @classmethod
    def from_bundle(cls, bundle: Bundle) -> NumpyExecutor:
        """The executor of a compiled bundle's encoder, weights file and preprocess."""
        m = bundle.parsed_manifest()
        return cls(m.encoder, tensors_from_bytes(bundle.files[m.weights], m.weights),
                   m.preprocess_config[0])

    @property
    def output_shape(self) -> tuple[int, int, int]:
        return self.spec.output_shape

    def reset(self) -> None:
        self._frames.clear()

    def check_stack(self, stack: np.ndarray) -> None:
        check_observation(self.spec, stack)

    def encode_stack(self, stack: np.ndarray) -> np.ndarray:
        """Encode a preprocessed (H, W, 3*S) uint8 observation -> (K, H', W') uint8.

        It replaces the frame stack: the next `push_frame` starts a new one.
        """
        self.check_stack(stack)
        self.reset()
        return self._run(stack_to_channels(stack, self.spec.frame_stack))

    def push_frame(self, frame: np.ndarray, crop: CropWindow | None = None) -> np.ndarray:
        """Preprocess one captured frame, add it to the stack and encode the stack.

        `crop` is the device's window of the frame; the task crop is placed inside it.
        """
        check_frame(frame)
        window = self.preprocess.window(frame.shape[0], frame.shape[1], crop)
        rgba = preprocess_frame(frame, self.spec.height, self.spec.width, window,
                                self.preprocess.filter)
        if not self._frames:
            self._frames.extend([rgba] * self.spec.frame_stack)
        else:
            self._frames.append(rgba)
        channels = np.concatenate([f.transpose(2, 0, 1) for f in self._frames], axis=0)
        return self._run(channels)

    def _run(self, channels: np.ndarray) -> np.ndarray:
        b = channels
        for i, layer in enumerate(self.spec.layers):
            if isinstance(layer, ConvLayer):
                w, bias = (self.weights[n] for n in weight_names(i))
                b = conv_layer(bytes_to_unit(b), w, bias, layer)
            else:
                b = pool_layer(b, layer)
        return b

    def close(self) -> None:
        self._frames.clear()
