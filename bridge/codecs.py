"""Payload codecs: observations (feature maps, raw frames, float vectors) and actions.

Each codec turns a value into a small fixed head plus a flat byte view of its array,
so a packet encoder can place both in one buffer with one copy. Decoding returns numpy
arrays that view the received bytes where the element type allows it (uint8); multi-byte
elements are big-endian on the wire and are converted to native arrays on decode.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from .errors import ProtocolError


class ObservationKind(IntEnum):
    """What a DATA packet carries (u8 on the wire)."""

    FEATURES = 1
    FRAME = 2
    VECTOR = 3


class PixelFormat(IntEnum):
    """Pixel layout of a raw frame (u8 on the wire); all are 8 bits per channel."""

    RGBA8 = 1
    RGB8 = 2
    GRAY8 = 3

    @property
    def channels(self) -> int:
        """Bytes per pixel."""
        return _PIXEL_CHANNELS[self]


_PIXEL_CHANNELS = {PixelFormat.RGBA8: 4, PixelFormat.RGB8: 3, PixelFormat.GRAY8: 1}


class ActionKind(IntEnum):
    """Which action space an ACTION packet's value belongs to (u8 on the wire)."""

    DISCRETE = 1
    MULTI_DISCRETE = 2
    BOX = 3


@dataclass(frozen=True, slots=True, eq=False)
class FeatureMap:
    """A quantised encoder output: ``data`` is uint8 (C, H, W); real value = ``scale * q``."""

    data: np.ndarray
    scale: float

    def dequantize(self) -> np.ndarray:
        """The float32 feature map this quantised map stands for."""
        return self.data.astype(np.float32) * np.float32(self.scale)


@dataclass(frozen=True, slots=True, eq=False)
class Frame:
    """A raw captured frame: ``data`` is uint8 (H, W, pixel_format.channels)."""

    data: np.ndarray
    pixel_format: PixelFormat


@dataclass(frozen=True, slots=True, eq=False)
class Vector:
    """A float vector (a state vector, a graph message): ``data`` is 1-D float32.

    Any numeric input (bool, integer or floating point, any shape) is flattened in
    C order and converted to float32 on construction, so ``Vector(x).data`` is always a
    1-D float32 array; it is ``x`` itself when ``x`` already is one. Other dtypes
    raise ProtocolError. The empty vector is allowed.
    """

    data: np.ndarray

    def __post_init__(self) -> None:
        array = np.asarray(self.data)
        if array.dtype.kind not in "biuf":
            raise ProtocolError(f"Vector dtype {array.dtype} is not numeric (bool, int, float)")
        array = array.astype(np.float32, copy=False)
        object.__setattr__(self, "data", array if array.ndim == 1 else array.reshape(-1))


Observation = FeatureMap | Frame | Vector
"""What a DATA packet carries."""

ActionValue = int | np.ndarray
"""An action: int (discrete), int64 vector (multi-discrete) or float32 vector (box)."""

_KIND = struct.Struct(">B")
_FEATURES_HEAD = struct.Struct(">BHHHf")  # kind, C, H, W, scale
_FRAME_HEAD = struct.Struct(">BHHB")  # kind, H, W, pixel format
_DISCRETE = struct.Struct(">Bq")  # kind, value
_VECTOR_HEAD = struct.Struct(">BI")  # kind, element count
_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF
_INT64 = np.dtype(">i8")
_FLOAT32 = np.dtype(">f4")


def _flat_bytes(array: np.ndarray) -> memoryview:
    return memoryview(np.ascontiguousarray(array)).cast("B")


def _check_dims(what: str, names: str, shape: tuple[int, ...]) -> None:
    for name, size in zip(names, shape, strict=False):
        if size > _U16_MAX:
            raise ProtocolError(f"{what} dimension {name}={size} exceeds {_U16_MAX}")


def _encode_vector(body: Vector) -> tuple[bytes, memoryview]:
    data = body.data
    if data.dtype != np.float32 or data.ndim != 1:
        raise ProtocolError(f"Vector data {data.dtype} {data.shape} is not a 1-D float32 array")
    if data.size > _U32_MAX:
        raise ProtocolError(f"Vector element count {data.size} exceeds {_U32_MAX}")
    head = _VECTOR_HEAD.pack(ObservationKind.VECTOR, data.size)
    return head, _flat_bytes(data.astype(_FLOAT32, copy=False))


def encode_observation(body: Observation) -> tuple[bytes, memoryview]:
    """Split an observation into its wire head and a flat view of its elements."""
    if type(body) is Vector:
        return _encode_vector(body)
    data = body.data
    if data.dtype != np.uint8:
        raise ProtocolError(f"{type(body).__name__} dtype {data.dtype} is not uint8")
    if type(body) is FeatureMap:
        if data.ndim != 3:
            raise ProtocolError(f"FeatureMap shape {data.shape} is not (C, H, W)")
        _check_dims("FeatureMap", "CHW", data.shape)
        head = _FEATURES_HEAD.pack(ObservationKind.FEATURES, *data.shape, body.scale)
        return head, _flat_bytes(data)
    if type(body) is Frame:
        fmt = PixelFormat(body.pixel_format)
        if data.ndim == 2 and fmt.channels == 1:
            data = data[:, :, None]
        if data.ndim != 3 or data.shape[2] != fmt.channels:
            raise ProtocolError(
                f"Frame shape {data.shape} is not (H, W, {fmt.channels}) for {fmt.name}"
            )
        _check_dims("Frame", "HW", data.shape)
        head = _FRAME_HEAD.pack(ObservationKind.FRAME, data.shape[0], data.shape[1], fmt)
        return head, _flat_bytes(data)
    raise ProtocolError(
        f"observation type {type(body).__name__} is not FeatureMap, Frame or Vector"
    )


def _require_exact(what: str, have: int, need: int) -> None:
    if have != need:
        raise ProtocolError(f"{what} length {have} does not match expected {need}")


def _require_head(what: str, have: int, head: struct.Struct) -> None:
    if have < head.size:
        raise ProtocolError(f"{what} length {have} is shorter than its {head.size}-byte head")


def decode_observation(buf: bytes | memoryview, offset: int) -> Observation:
    """Decode the observation that fills ``buf[offset:]``.

    uint8 arrays (FEATURES, FRAME) view ``buf``; a VECTOR is copied into a native float32
    array, bit for bit (NaN payloads and infinities included).
    """
    remaining = len(buf) - offset
    _require_head("observation", remaining, _KIND)
    (kind,) = _KIND.unpack_from(buf, offset)
    if kind == ObservationKind.FEATURES:
        _require_head("FEATURES body", remaining, _FEATURES_HEAD)
        _, c, h, w, scale = _FEATURES_HEAD.unpack_from(buf, offset)
        count = c * h * w
        _require_exact("FEATURES data", remaining - _FEATURES_HEAD.size, count)
        start = offset + _FEATURES_HEAD.size
        data = np.frombuffer(buf, np.uint8, count, start).reshape(c, h, w)
        return FeatureMap(data, scale)
    if kind == ObservationKind.FRAME:
        _require_head("FRAME body", remaining, _FRAME_HEAD)
        _, h, w, fmt_code = _FRAME_HEAD.unpack_from(buf, offset)
        try:
            fmt = PixelFormat(fmt_code)
        except ValueError:
            raise ProtocolError(f"pixel format {fmt_code} is not one of 1..3") from None
        count = h * w * fmt.channels
        _require_exact("FRAME data", remaining - _FRAME_HEAD.size, count)
        start = offset + _FRAME_HEAD.size
        data = np.frombuffer(buf, np.uint8, count, start).reshape(h, w, fmt.channels)
        return Frame(data, fmt)
    if kind == ObservationKind.VECTOR:
        _require_head("VECTOR body", remaining, _VECTOR_HEAD)
        count = _VECTOR_HEAD.unpack_from(buf, offset)[1]
        _require_exact("VECTOR data", remaining - _VECTOR_HEAD.size, count * _FLOAT32.itemsize)
        start = offset + _VECTOR_HEAD.size
        return Vector(np.frombuffer(buf, _FLOAT32, count, start).astype(np.float32))
    raise ProtocolError(f"observation kind {kind} is not one of 1..3")


def encode_action(value: ActionValue) -> tuple[bytes, memoryview | bytes]:
    """Split an action into its wire head and the bytes of its elements.

    Integers (Python or numpy, 0-d arrays included) are DISCRETE; integer vectors are
    MULTI_DISCRETE; floating-point values are BOX, flattened to a float32 vector.
    """
    if isinstance(value, (int, np.integer)):
        return _DISCRETE.pack(ActionKind.DISCRETE, int(value)), b""
    array = np.asarray(value)
    if array.dtype.kind in "iub":
        if array.ndim == 0:
            return _DISCRETE.pack(ActionKind.DISCRETE, int(array)), b""
        kind, wire = ActionKind.MULTI_DISCRETE, array.astype(_INT64, copy=False)
    elif array.dtype.kind == "f":
        kind, wire = ActionKind.BOX, array.astype(_FLOAT32, copy=False)
    else:
        raise ProtocolError(f"action dtype {array.dtype} is neither integer nor float")
    wire = wire.reshape(-1)
    return _VECTOR_HEAD.pack(kind, wire.size), _flat_bytes(wire)


def decode_action(buf: bytes | memoryview, offset: int) -> ActionValue:
    """Decode the action that fills ``buf[offset:]`` into an int or a native numpy vector."""
    remaining = len(buf) - offset
    _require_head("action", remaining, _KIND)
    (kind,) = _KIND.unpack_from(buf, offset)
    if kind == ActionKind.DISCRETE:
        _require_exact("DISCRETE action", remaining, _DISCRETE.size)
        return _DISCRETE.unpack_from(buf, offset)[1]
    if kind in (ActionKind.MULTI_DISCRETE, ActionKind.BOX):
        _require_head("vector action", remaining, _VECTOR_HEAD)
        count = _VECTOR_HEAD.unpack_from(buf, offset)[1]
        wire_type, native = (
            (_INT64, np.int64) if kind == ActionKind.MULTI_DISCRETE else (_FLOAT32, np.float32)
        )
        _require_exact(
            "vector action data", remaining - _VECTOR_HEAD.size, count * wire_type.itemsize
        )
        start = offset + _VECTOR_HEAD.size
        return np.frombuffer(buf, wire_type, count, start).astype(native)
    raise ProtocolError(f"action kind {kind} is not one of 1..3")
