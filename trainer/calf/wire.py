"""Environment state on the bridge: state vectors carried losslessly in DATA packets.

The bridge's FEATURES body holds uint8 (C, H, W) data. A state vector (CartPole's four
floats, MiniGrid's symbolic codes) rides in it as its little-endian float32 bytes, shape
(1, 1, 4 * n), with ``scale`` 0 marking "raw float32 bytes, not quantised codes", so the policy
sees exactly the numbers it was trained on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bridge import FeatureMap

_F32 = np.dtype("<f4")
RAW_FLOAT32_SCALE = 0.0


def encode_state(obs: Any) -> FeatureMap:
    """A state vector (any shape, flattened) as a FEATURES body."""
    raw = np.ascontiguousarray(np.asarray(obs, dtype=_F32).ravel()).view(np.uint8)
    return FeatureMap(raw.reshape(1, 1, -1), RAW_FLOAT32_SCALE)


def decode_state(body: Any) -> np.ndarray:
    """The float32 vector an ``encode_state`` body carries; ValueError for anything else."""
    if not isinstance(body, FeatureMap) or body.scale != RAW_FLOAT32_SCALE:
        raise ValueError(f"DATA body {type(body).__name__} is not a raw float32 state vector")
    data = np.ascontiguousarray(body.data).reshape(-1)
    if data.size % _F32.itemsize:
        raise ValueError(f"state body length {data.size} is not a multiple of 4 bytes")
    return data.view(_F32).astype(np.float32)
