"""Packet types, their fields, and their byte layout (see docs/protocol.md).

Every packet is a 5-byte header -- type (u8) and payload length (u32), big-endian --
followed by the payload. All multi-byte fields are big-endian. ``encode`` builds the
whole packet in one buffer; ``decode_payload`` turns a received payload back into a
packet object.
"""

from __future__ import annotations

import json
import re
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from .codecs import (
    ActionValue,
    Observation,
    decode_action,
    decode_observation,
    encode_action,
    encode_observation,
)
from .errors import ErrorCode, ProtocolError

PROTOCOL_VERSION = 1
"""Carried in every HELLO; a server rejects versions it does not speak."""

HEADER = struct.Struct(">BI")
HEADER_SIZE = HEADER.size
MAX_PAYLOAD = 16 * 1024 * 1024
"""Largest payload any peer accepts; a connection may configure a lower limit."""


class PacketType(IntEnum):
    """The header's type byte."""

    HELLO = 1
    DATA = 2
    ACTION = 3
    HEARTBEAT = 4
    CONTROL = 5
    ERROR = 6
    BYE = 7


class HelloStage(IntEnum):
    """Step of the authentication handshake a HELLO belongs to."""

    CLIENT_HELLO = 1
    """client -> server: version and device id."""
    CHALLENGE = 2
    """server -> client: a fresh nonce in ``token``."""
    RESPONSE = 3
    """client -> server: HMAC-SHA256(key, nonce || device_id || version) in ``token``."""
    ACCEPT = 4
    """server -> client: the session is authenticated."""


@dataclass(frozen=True, slots=True)
class Hello:
    """One handshake step; ``token`` is the nonce (CHALLENGE) or the MAC (RESPONSE)."""

    stage: HelloStage
    device_id: str = ""
    token: bytes = b""
    version: int = PROTOCOL_VERSION


BUNDLE_CLAIM = 1
"""First byte of a CLIENT_HELLO token that announces the device's encoder bundle; a token that
is empty or starts with any other byte is padding (its content ignored)."""
_CLAIM_HEAD = 1 + 32 + 1  # the claim byte, the 32-byte encoder hash, the profile length
_HEX64 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True, slots=True)
class BundleClaim:
    """What a device's CLIENT_HELLO announces about its encoder bundle (docs/protocol.md).

    ``encoder`` is the encoder hash of the bundle, 64 lowercase hex digits (the spec and
    weights it encodes with; ``shaders.encoder_file.encoder_hash``, the same for the training
    run the bundle was exported from), ``profile`` the device profile it was compiled for.
    A server that serves another run's policy refuses it with ERROR(BUNDLE_REFUSED).
    """

    encoder: str
    profile: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.encoder, str) or not _HEX64.fullmatch(self.encoder):
            raise ValueError(f"bundle claim encoder = {self.encoder!r:.80}: must be 64 "
                             "lowercase hex digits (a sha256)")
        size = len(self.profile.encode())
        if size > _SHORT_TEXT_MAX - _CLAIM_HEAD:
            raise ValueError(f"bundle claim profile length {size} exceeds "
                             f"{_SHORT_TEXT_MAX - _CLAIM_HEAD} bytes")

    @property
    def short(self) -> str:
        """The first 12 hex digits of the encoder hash, as messages name it."""
        return self.encoder[:12]

    def to_token(self) -> bytes:
        """The CLIENT_HELLO token: claim byte 1, the hash's 32 bytes, u8 length, profile."""
        profile = self.profile.encode()
        return bytes([BUNDLE_CLAIM]) + bytes.fromhex(self.encoder) + bytes([len(profile)]) \
            + profile

    @classmethod
    def from_token(cls, token: bytes | memoryview) -> BundleClaim | None:
        """The claim a CLIENT_HELLO token carries, or None for padding (empty, or a first byte
        other than ``BUNDLE_CLAIM``); bytes after the claim are ignored. A claim cut short is
        a ProtocolError (MALFORMED)."""
        token = bytes(token)
        if not token or token[0] != BUNDLE_CLAIM:
            return None
        if len(token) < _CLAIM_HEAD:
            raise ProtocolError(f"CLIENT_HELLO token: a bundle claim is at least {_CLAIM_HEAD} "
                                f"bytes, got {len(token)}")
        end = _CLAIM_HEAD + token[_CLAIM_HEAD - 1]
        if len(token) < end:
            raise ProtocolError(f"CLIENT_HELLO token: bundle claim profile ends at byte {end}, "
                                f"past the token's {len(token)}")
        return cls(token[1:33].hex(), _text("CLIENT_HELLO bundle claim profile",
                                            token[_CLAIM_HEAD:end]))


@dataclass(frozen=True, slots=True, eq=False)
class Data:
    """An observation sent for a decision; ``t_send_ns`` is the sender's monotonic clock."""

    stream_id: int
    seq: int
    body: Observation
    t_send_ns: int = field(default_factory=time.monotonic_ns)


@dataclass(frozen=True, slots=True, eq=False)
class Action:
    """The answer to one DATA packet.

    ``stream_id``, ``seq`` and ``t_send_ns`` echo the DATA packet; ``t_recv_ns`` and
    ``t_reply_ns`` are the server's monotonic clock when the DATA arrived and when the
    ACTION was sent. Only differences within one clock are meaningful.
    """

    stream_id: int
    seq: int
    value: ActionValue
    t_send_ns: int
    t_recv_ns: int
    t_reply_ns: int

    @property
    def server_ns(self) -> int:
        """Time the server spent between receiving the DATA and replying."""
        return self.t_reply_ns - self.t_recv_ns

    def round_trip_ns(self, t_now_ns: int | None = None) -> int:
        """Sender-side round trip: now (sender's monotonic clock) minus ``t_send_ns``."""
        return (time.monotonic_ns() if t_now_ns is None else t_now_ns) - self.t_send_ns


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Liveness probe; the receiver of a probe (``echo=False``) answers with ``echo=True``."""

    t_ns: int = field(default_factory=time.monotonic_ns)
    echo: bool = False


@dataclass(frozen=True, slots=True)
class Control:
    """An out-of-band command with JSON-serialisable arguments."""

    command: str
    args: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Error:
    """A protocol or session error; the sender closes the connection after it."""

    code: int
    message: str = ""


@dataclass(frozen=True, slots=True)
class Bye:
    """Orderly end of a session."""

    reason: str = ""


Packet = Hello | Data | Action | Heartbeat | Control | Error | Bye

_HELLO_HEAD = struct.Struct(">HBB")  # version, stage, device id length
_U8 = struct.Struct(">B")
_DATA_HEAD = struct.Struct(">IQQ")  # stream id, seq, t_send_ns
_ACTION_HEAD = struct.Struct(">IQQQQ")  # stream id, seq, t_send_ns, t_recv_ns, t_reply_ns
_HEARTBEAT = struct.Struct(">QB")  # t_ns, echo flag
_ERROR_HEAD = struct.Struct(">H")  # code
_NO_FIELDS = struct.Struct(">")
_SHORT_TEXT_MAX = 0xFF

HELLO_MAX_PAYLOAD = _HELLO_HEAD.size + _SHORT_TEXT_MAX + _U8.size + _SHORT_TEXT_MAX
"""Largest legal HELLO payload (515 bytes): a 255-byte device id and a 255-byte token."""


def _allocate(ptype: PacketType, payload_len: int, max_payload: int) -> bytearray:
    if payload_len > max_payload:
        raise ProtocolError(
            f"{ptype.name} payload length {payload_len} exceeds max_payload {max_payload}",
            ErrorCode.OVERSIZED,
        )
    buf = bytearray(HEADER_SIZE + payload_len)
    HEADER.pack_into(buf, 0, ptype, payload_len)
    return buf


def _with_fixed_head(
    ptype: PacketType, head: struct.Struct, values: tuple, tail_head: bytes, tail, max_payload: int
) -> bytearray:
    """Packet = header | fixed head | codec head | codec data, built with one allocation."""
    tail_start = HEADER_SIZE + head.size + len(tail_head)
    buf = _allocate(ptype, tail_start - HEADER_SIZE + len(tail), max_payload)
    head.pack_into(buf, HEADER_SIZE, *values)
    buf[HEADER_SIZE + head.size : tail_start] = tail_head
    buf[tail_start:] = tail
    return buf


def _short_text(name: str, text: str) -> bytes:
    raw = text.encode()
    if len(raw) > _SHORT_TEXT_MAX:
        raise ProtocolError(f"{name} length {len(raw)} exceeds {_SHORT_TEXT_MAX} bytes")
    return raw


def _encode_hello(p: Hello, max_payload: int) -> bytearray:
    device_id = _short_text("device_id", p.device_id)
    if len(p.token) > _SHORT_TEXT_MAX:
        raise ProtocolError(f"token length {len(p.token)} exceeds {_SHORT_TEXT_MAX} bytes")
    tail = device_id + _U8.pack(len(p.token)) + p.token
    return _with_fixed_head(
        PacketType.HELLO,
        _HELLO_HEAD,
        (p.version, p.stage, len(device_id)),
        b"",
        tail,
        max_payload,
    )


def _encode_data(p: Data, max_payload: int) -> bytearray:
    head, data = encode_observation(p.body)
    return _with_fixed_head(
        PacketType.DATA, _DATA_HEAD, (p.stream_id, p.seq, p.t_send_ns), head, data, max_payload
    )


def _encode_action(p: Action, max_payload: int) -> bytearray:
    head, data = encode_action(p.value)
    values = (p.stream_id, p.seq, p.t_send_ns, p.t_recv_ns, p.t_reply_ns)
    return _with_fixed_head(PacketType.ACTION, _ACTION_HEAD, values, head, data, max_payload)


def _encode_heartbeat(p: Heartbeat, max_payload: int) -> bytearray:
    return _with_fixed_head(
        PacketType.HEARTBEAT, _HEARTBEAT, (p.t_ns, p.echo), b"", b"", max_payload
    )


def _encode_control(p: Control, max_payload: int) -> bytearray:
    command = _short_text("command", p.command)
    args = json.dumps(dict(p.args), separators=(",", ":")).encode() if p.args else b""
    return _with_fixed_head(PacketType.CONTROL, _U8, (len(command),), command, args, max_payload)


def _encode_error(p: Error, max_payload: int) -> bytearray:
    return _with_fixed_head(
        PacketType.ERROR, _ERROR_HEAD, (p.code,), b"", p.message.encode(), max_payload
    )


def _encode_bye(p: Bye, max_payload: int) -> bytearray:
    return _with_fixed_head(PacketType.BYE, _NO_FIELDS, (), b"", p.reason.encode(), max_payload)


_ENCODERS: dict[type, Callable[[Any, int], bytearray]] = {
    Hello: _encode_hello,
    Data: _encode_data,
    Action: _encode_action,
    Heartbeat: _encode_heartbeat,
    Control: _encode_control,
    Error: _encode_error,
    Bye: _encode_bye,
}


def encode(packet: Packet, max_payload: int = MAX_PAYLOAD) -> bytearray:
    """The complete wire bytes (header and payload) of ``packet``.

    Raises ProtocolError when a field does not fit its wire type or the payload
    exceeds ``max_payload``.
    """
    try:
        encoder = _ENCODERS[type(packet)]
    except KeyError:
        raise TypeError(f"{type(packet).__name__} is not a bridge packet") from None
    try:
        return encoder(packet, max_payload)
    except struct.error as exc:
        raise ProtocolError(f"{type(packet).__name__} field out of range: {exc}") from None


def _text(what: str, raw: bytes | memoryview) -> str:
    try:
        return bytes(raw).decode()
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} is not valid UTF-8") from None


def _require_min(ptype: PacketType, payload: bytes | memoryview, minimum: int) -> None:
    if len(payload) < minimum:
        raise ProtocolError(
            f"{ptype.name} payload length {len(payload)} is shorter than minimum {minimum}"
        )


def _decode_hello(payload: bytes | memoryview) -> Hello:
    _require_min(PacketType.HELLO, payload, _HELLO_HEAD.size + 1)
    version, stage_code, id_len = _HELLO_HEAD.unpack_from(payload)
    try:
        stage = HelloStage(stage_code)
    except ValueError:
        raise ProtocolError(f"HELLO stage {stage_code} is not one of 1..4") from None
    id_end = _HELLO_HEAD.size + id_len
    _require_min(PacketType.HELLO, payload, id_end + 1)
    (token_len,) = _U8.unpack_from(payload, id_end)
    expected = id_end + 1 + token_len
    if len(payload) != expected:
        raise ProtocolError(f"HELLO payload length {len(payload)} does not match {expected}")
    device_id = _text("HELLO device_id", payload[_HELLO_HEAD.size : id_end])
    return Hello(stage, device_id, bytes(payload[id_end + 1 :]), version)


def _decode_data(payload: bytes | memoryview) -> Data:
    _require_min(PacketType.DATA, payload, _DATA_HEAD.size)
    stream_id, seq, t_send = _DATA_HEAD.unpack_from(payload)
    return Data(stream_id, seq, decode_observation(payload, _DATA_HEAD.size), t_send)


def _decode_action(payload: bytes | memoryview) -> Action:
    _require_min(PacketType.ACTION, payload, _ACTION_HEAD.size)
    stream_id, seq, t_send, t_recv, t_reply = _ACTION_HEAD.unpack_from(payload)
    value = decode_action(payload, _ACTION_HEAD.size)
    return Action(stream_id, seq, value, t_send, t_recv, t_reply)


def _decode_heartbeat(payload: bytes | memoryview) -> Heartbeat:
    if len(payload) != _HEARTBEAT.size:
        raise ProtocolError(
            f"HEARTBEAT payload length {len(payload)} does not match {_HEARTBEAT.size}"
        )
    t_ns, echo = _HEARTBEAT.unpack_from(payload)
    if echo > 1:
        raise ProtocolError(f"HEARTBEAT echo flag {echo} is not 0 or 1")
    return Heartbeat(t_ns, bool(echo))


def _decode_control(payload: bytes | memoryview) -> Control:
    _require_min(PacketType.CONTROL, payload, 1)
    command_end = 1 + payload[0]
    _require_min(PacketType.CONTROL, payload, command_end)
    command = _text("CONTROL command", payload[1:command_end])
    if len(payload) == command_end:
        return Control(command)
    try:
        args = json.loads(_text("CONTROL args", payload[command_end:]))
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"CONTROL args are not JSON: {exc}") from None
    if not isinstance(args, dict):
        raise ProtocolError(f"CONTROL args are a JSON {type(args).__name__}, not an object")
    return Control(command, args)


def _decode_error(payload: bytes | memoryview) -> Error:
    _require_min(PacketType.ERROR, payload, _ERROR_HEAD.size)
    (code,) = _ERROR_HEAD.unpack_from(payload)
    return Error(code, _text("ERROR message", payload[_ERROR_HEAD.size :]))


def _decode_bye(payload: bytes | memoryview) -> Bye:
    return Bye(_text("BYE reason", payload))


_DECODERS: dict[int, Callable[[bytes | memoryview], Packet]] = {
    PacketType.HELLO: _decode_hello,
    PacketType.DATA: _decode_data,
    PacketType.ACTION: _decode_action,
    PacketType.HEARTBEAT: _decode_heartbeat,
    PacketType.CONTROL: _decode_control,
    PacketType.ERROR: _decode_error,
    PacketType.BYE: _decode_bye,
}


def check_header(
    ptype: int, length: int, max_payload: int, limit_name: str = "max_payload"
) -> None:
    """Reject a header whose type is unknown or whose length exceeds ``max_payload``.

    ``limit_name`` names the limit in the error message.
    """
    if ptype not in _DECODERS:
        raise ProtocolError(
            f"packet type {ptype} is not one of 1..{len(_DECODERS)}", ErrorCode.UNKNOWN_TYPE
        )
    if length > max_payload:
        raise ProtocolError(
            f"payload length {length} exceeds {limit_name} {max_payload}", ErrorCode.OVERSIZED
        )


def decode_payload(ptype: int, payload: bytes | memoryview) -> Packet:
    """The packet of type ``ptype`` whose payload is exactly ``payload``.

    Feature and frame arrays in the result are read-only views of ``payload``.
    """
    try:
        decoder = _DECODERS[ptype]
    except KeyError:
        raise ProtocolError(
            f"packet type {ptype} is not one of 1..{len(_DECODERS)}", ErrorCode.UNKNOWN_TYPE
        ) from None
    return decoder(payload)
