"""How graph units talk over the bridge: observations as DATA bodies, decisions as ACTIONs.

Observations:

- a uint8 image (H, W, C) travels as a FeatureMap (C, H, W) with scale 1.0 (lossless);
- any float vector travels losslessly as a FeatureMap of shape (1, n, 4) holding the big-endian
  float32 bytes of each element, marked by ``scale = 0.0`` (a quantised map never has scale 0).

Decisions are a MULTI_DISCRETE action ``[kind, arg]``: ``[0, a]`` act with discrete action
``a``, ``[1, i]`` delegate to the unit at config position ``i``, ``[2, 0]`` return.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bridge import FeatureMap, Observation
from trainer.graph.decision import Decision
from trainer.graph.spec import GraphSpec

ACT, DELEGATE, RETURN = 0, 1, 2
_F32 = np.dtype(">f4")


def encode_obs(obs: Any) -> Observation:
    """Wrap one observation as a bridge observation body."""
    arr = np.asarray(obs)
    if arr.dtype == np.uint8 and arr.ndim == 3:
        return FeatureMap(np.ascontiguousarray(arr.transpose(2, 0, 1)), 1.0)
    if arr.dtype.kind in "fiu":
        flat = np.ascontiguousarray(arr.reshape(-1), dtype=_F32)
        return FeatureMap(flat.view(np.uint8).reshape(1, -1, 4), 0.0)
    raise ValueError(f"observation dtype={arr.dtype} shape={arr.shape} has no wire encoding "
                     "(uint8 (H, W, C) images or numeric vectors)")


def decode_obs(body: Observation) -> np.ndarray:
    """The observation ``encode_obs`` wrapped (float vectors come back as float32, 1-D)."""
    if not isinstance(body, FeatureMap):
        raise ValueError(f"observation body {type(body).__name__} is not a FeatureMap")
    data = body.data
    if body.scale == 0.0:
        if data.ndim != 3 or data.shape[0] != 1 or data.shape[2] != 4:
            raise ValueError(f"raw float32 map shape={data.shape} is not (1, n, 4)")
        return np.ascontiguousarray(data).reshape(-1).view(_F32).astype(np.float32)
    return np.ascontiguousarray(data.transpose(1, 2, 0))


def encode_decision(decision: Decision, spec: GraphSpec) -> np.ndarray:
    """A Decision as the ``[kind, arg]`` int64 vector."""
    if decision.kind == "act":
        value = np.asarray(decision.action)
        if value.size != 1 or value.dtype.kind not in "iu":
            raise ValueError(f"action={decision.action!r} is not one discrete action")
        return np.array([ACT, int(value.reshape(()))], dtype=np.int64)
    if decision.kind == "delegate":
        return np.array([DELEGATE, spec.index(decision.target)], dtype=np.int64)
    return np.array([RETURN, 0], dtype=np.int64)


def decode_decision(value: Any, spec: GraphSpec) -> Decision:
    """Inverse of ``encode_decision``; ValueError naming the field for a malformed value."""
    arr = np.asarray(value)
    if arr.shape != (2,):
        raise ValueError(f"decision shape={arr.shape} is not (2,) [kind, arg]")
    kind, arg = int(arr[0]), int(arr[1])
    if kind == ACT:
        return Decision.act(arg)
    if kind == DELEGATE:
        return Decision.delegate(spec.name_at(arg))
    if kind == RETURN:
        return Decision.ret()
    raise ValueError(f"decision kind={kind} is not one of 0 (act), 1 (delegate), 2 (return)")
