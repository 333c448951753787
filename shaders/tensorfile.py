"""Safetensors files read and written with numpy alone.

The device must load encoder weights without torch or the safetensors wheel, and nothing it reads
may be a pickle. The format is small: an 8-byte little-endian header length, a JSON header
mapping each tensor name to its dtype, shape and byte offsets, then the raw little-endian data.
Files written here load with `safetensors.numpy.load_file` and vice versa. `tensors_to_bytes`
and `tensors_from_bytes` are the same format in memory (a bundle's weights file, say).
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import numpy as np

_DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "U8": np.uint8,
           "I8": np.int8, "I32": np.int32, "I64": np.int64}
_NAMES = {np.dtype(v): k for k, v in _DTYPES.items()}
MAX_HEADER_BYTES = 100 * 1024 * 1024


def save_tensors(path: str | Path, tensors: dict[str, np.ndarray],
                 metadata: dict[str, str] | None = None) -> str:
    """Write `tensors` to `path`; return the file's sha256 hex digest."""
    payload = tensors_to_bytes(tensors, metadata)
    Path(path).write_bytes(payload)
    return hashlib.sha256(payload).hexdigest()


def tensors_to_bytes(tensors: dict[str, np.ndarray],
                     metadata: dict[str, str] | None = None) -> bytes:
    """`tensors` as the bytes of a safetensors file."""
    header: dict[str, object] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    blobs, offset = [], 0
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name])
        if arr.dtype not in _NAMES:
            raise ValueError(f"tensor {name!r}: dtype {arr.dtype} is not supported")
        data = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": _NAMES[arr.dtype], "shape": list(arr.shape),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    head = json.dumps(header, separators=(",", ":"), sort_keys=True).encode()
    head += b" " * (-len(head) % 8)
    return struct.pack("<Q", len(head)) + head + b"".join(blobs)


def load_tensors(path: str | Path) -> dict[str, np.ndarray]:
    """Read every tensor of a safetensors file (copies, so the file can be closed)."""
    return tensors_from_bytes(Path(path).read_bytes(), path)


def tensors_from_bytes(raw: bytes, path: str | Path = "<bytes>") -> dict[str, np.ndarray]:
    """Every tensor of the bytes of a safetensors file (copies); errors name ``path``."""
    if len(raw) < 8:
        raise ValueError(f"{path}: too short to be a safetensors file ({len(raw)} bytes)")
    (n,) = struct.unpack_from("<Q", raw, 0)
    if n > min(MAX_HEADER_BYTES, len(raw) - 8):
        raise ValueError(f"{path}: header length {n} exceeds the file or {MAX_HEADER_BYTES}")
    try:
        header = json.loads(raw[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: header is not JSON ({exc})") from None
    body = memoryview(raw)[8 + n:]
    out: dict[str, np.ndarray] = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype = _DTYPES.get(info.get("dtype"))
        if dtype is None:
            raise ValueError(f"{path}: tensor {name!r} has unsupported dtype {info.get('dtype')!r}")
        start, end = info["data_offsets"]
        shape = tuple(info["shape"])
        count = int(np.prod(shape)) if shape else 1
        if not 0 <= start <= end <= len(body) or end - start != count * np.dtype(dtype).itemsize:
            raise ValueError(f"{path}: tensor {name!r} offsets {start}..{end} do not match shape "
                             f"{shape} of {info['dtype']}")
        out[name] = np.frombuffer(body[start:end], dtype=np.dtype(dtype).newbyteorder("<")) \
            .astype(dtype).reshape(shape)
    return out


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
