"""CAN actuator sink: policy actions -> CAN frames through python-can.

A :class:`CanSinkConfig` (TOML ``[can]`` table, see :func:`load_can_config`) maps action
values to signals packed into frames:

* arbitration ids are 11-bit, or 29-bit with ``extended = true``;
* a signal is either a ``struct`` field (``format = "<h"`` at ``byte_offset``) or a bit field
  (``start_bit``, ``length``, ``byte_order`` ``"little"``/``"big"`` with DBC numbering:
  Intel start bit is the LSB, Motorola start bit is the MSB), with ``raw = round((value -
  offset) / scale)``, clamped to ``minimum``/``maximum`` and to what the field can hold;
  every clamp is counted in :attr:`CanSink.stats`;
* ``min_interval_s`` per frame rate-limits sends: an action arriving sooner is held and
  replaced by newer ones (coalesced, counted) until :meth:`CanSink.poll` or the next
  :meth:`CanSink.send` finds the interval elapsed;
* error frames received on the bus (SocketCAN ``CAN_ERR_*`` classes) update
  :attr:`CanSink.state`; bus-off refuses sends with :class:`CanBusOffError` until
  :meth:`CanSink.recover` re-opens the bus;
* :meth:`CanSink.close` sends each frame's ``safe`` values (the neutral command) first.

:class:`CanActionSink` is the run loop's ``[actuator] type = "can"`` plug-in around it: it
re-opens the bus after bus-off instead of stopping the loop.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from device.actuate import ActionSink
from device.schema import (
    AnyTable,
    Bool,
    ConfigError,
    Either,
    Float,
    Int,
    Str,
    TableArray,
    check_object,
    setting,
    table_of,
)

log = logging.getLogger(__name__)

STD_ID_MAX, EXT_ID_MAX = 0x7FF, 0x1FFFFFFF
CAN_MAX_LEN, CANFD_MAX_LEN = 8, 64
# SocketCAN error frame classes (linux/can/error.h), carried in the arbitration id.
CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100
CAN_ERR_CRTL_WARNING = 0x04 | 0x08  # data[1]: RX/TX warning level reached
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20  # data[1]: RX/TX error passive
CAN_ERR_CRTL_ACTIVE = 0x40  # data[1]: back to error active
_STRUCT_CODES = "bBhHiIlLqQefd"
_FLOAT_CODES = "efd"

Action = Mapping[str, float] | Sequence[float]


class CanBusOffError(RuntimeError):
    """The controller is bus-off; sends are refused until :meth:`CanSink.recover`."""


class BusState(enum.Enum):
    ACTIVE = "active"
    WARNING = "warning"
    PASSIVE = "passive"
    BUS_OFF = "bus-off"
    CLOSED = "closed"


def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"{where} {msg}")


def _num(where: str, value: object) -> float:
    _check(
        isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value),
        where,
        f"= {value!r} must be a finite number",
    )
    return float(value)  # type: ignore[arg-type]


@dataclass(frozen=True)
class SignalSpec:
    """One value in a frame. Exactly one of ``format`` and ``start_bit`` is set.

    ``action`` picks the value: a key of a mapping action or an index into a sequence action;
    by default the signal's ``name`` as a key.
    """

    name: str = setting(kind=Str(min_len=1), doc="signal name (the action key by default)")
    format: str | None = setting(None, Str(), "struct code such as \"<h\" (a struct field)")
    byte_offset: int = setting(0, Int(0), "first byte of a struct field")
    start_bit: int | None = setting(None, Int(0), "DBC start bit of a bit field")
    length: int | None = setting(None, Int(), "bits of a bit field, 1..64")
    byte_order: str = setting("little", Str(("little", "big")),
                              "bit field order: Intel (little) or Motorola (big)")
    signed: bool = setting(False, Bool(), "bit field holds a signed value")
    scale: float = setting(1.0, Float(), "raw = round((value - offset) / scale); not 0")
    offset: float = setting(0.0, Float(), "see scale")
    minimum: float | None = setting(None, Float(), "clamp values below to this")
    maximum: float | None = setting(None, Float(), "clamp values above to this")
    action: str | int | None = setting(None, Either((Str(min_len=1), Int(0))),
                                       "key of a mapping action or index into a sequence one")
    initial: float = setting(0.0, Float(), "value sent before an action sets it")

    def validate(self, where: str, frame_len: int) -> None:
        _check(isinstance(self.name, str) and bool(self.name), f"{where}.name", "must be set")
        _check(
            (self.format is None) != (self.start_bit is None),
            where,
            "needs exactly one of format (struct) or start_bit/length (bit field)",
        )
        _check(_num(f"{where}.scale", self.scale) != 0, f"{where}.scale", "must not be 0")
        _num(f"{where}.offset", self.offset)
        _num(f"{where}.initial", self.initial)
        for k in ("minimum", "maximum"):
            if getattr(self, k) is not None:
                _num(f"{where}.{k}", getattr(self, k))
        if self.minimum is not None and self.maximum is not None:
            _check(
                self.minimum <= self.maximum,
                f"{where}.minimum",
                f"= {self.minimum} is above maximum = {self.maximum}",
            )
        a = self.action
        _check(
            a is None or isinstance(a, str) or (isinstance(a, int) and a >= 0),
            f"{where}.action",
            f"= {a!r} must be a key or an index >= 0",
        )
        if self.format is not None:
            fmt = self.format
            _check(
                isinstance(fmt, str)
                and len(fmt) in (1, 2)
                and fmt[-1] in _STRUCT_CODES
                and (len(fmt) == 1 or fmt[0] in "<>"),
                f"{where}.format",
                f"= {fmt!r} must be one struct code of {_STRUCT_CODES!r} after '<' or '>'",
            )
            _check(
                isinstance(self.byte_offset, int)
                and 0 <= self.byte_offset <= frame_len - struct.calcsize(fmt),
                f"{where}.byte_offset",
                f"= {self.byte_offset} out of range 0..{frame_len - struct.calcsize(fmt)} "
                f"for {fmt!r} in a {frame_len}-byte frame",
            )
        else:
            _check(
                self.byte_order in ("little", "big"),
                f"{where}.byte_order",
                f"= {self.byte_order!r} must be 'little' or 'big'",
            )
            _check(
                isinstance(self.length, int) and 1 <= self.length <= 64,
                f"{where}.length",
                f"= {self.length!r} out of range 1..64",
            )
            _check(
                isinstance(self.start_bit, int) and 0 <= self.start_bit < frame_len * 8,
                f"{where}.start_bit",
                f"= {self.start_bit!r} out of range 0..{frame_len * 8 - 1}",
            )
            positions = _bit_positions(self.start_bit, self.length, self.byte_order)
            _check(
                all(0 <= p < frame_len * 8 for p in positions),
                where,
                f"bits run outside the {frame_len}-byte frame",
            )

    @property
    def bits(self) -> list[int]:
        """Frame bit positions (byte * 8 + bit, bit 0 the LSB), MSB of the value first."""
        if self.format is not None:
            size = struct.calcsize(self.format)
            return [self.byte_offset * 8 + i for i in range(size * 8)]
        assert self.start_bit is not None and self.length is not None
        return _bit_positions(self.start_bit, self.length, self.byte_order)

    @property
    def raw_range(self) -> tuple[float, float]:
        """The raw values the field can hold."""
        if self.format is not None:
            code = self.format[-1]
            if code in _FLOAT_CODES:
                return -math.inf, math.inf
            bits = struct.calcsize(self.format) * 8
            signed = code.islower()
        else:
            assert self.length is not None
            bits, signed = self.length, self.signed
        if signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1

    def encode(self, value: float) -> tuple[int | float, bool]:
        """(raw value, saturated) for a physical value."""
        if not math.isfinite(value):
            raise ValueError(f"signal {self.name!r} got a non-finite value {value!r}")
        saturated = False
        lo = -math.inf if self.minimum is None else self.minimum
        hi = math.inf if self.maximum is None else self.maximum
        if not lo <= value <= hi:
            value, saturated = min(max(value, lo), hi), True
        raw: float = (value - self.offset) / self.scale
        rlo, rhi = self.raw_range
        if not math.isinf(rlo):
            raw = round(raw)
        if not rlo <= raw <= rhi:
            raw, saturated = min(max(raw, rlo), rhi), True
        return (int(raw) if not math.isinf(rlo) else raw), saturated

    def pack_into(self, buf: bytearray, raw: int | float) -> None:
        if self.format is not None:
            fmt = self.format if self.format[0] in "<>" else "<" + self.format
            struct.pack_into(fmt, buf, self.byte_offset, raw)
            return
        assert self.length is not None
        u = int(raw) & ((1 << self.length) - 1)  # two's complement for signed fields
        for i, pos in enumerate(self.bits):
            byte, bit = divmod(pos, 8)
            if (u >> (self.length - 1 - i)) & 1:
                buf[byte] |= 1 << bit
            else:
                buf[byte] &= ~(1 << bit)


SIGNAL_TABLE = table_of(SignalSpec, "One signal of the frame: a struct field or a bit field.")


def _hex(value: object) -> str:
    return f"0x{value:X}" if isinstance(value, int) else repr(value)


def _bit_positions(start: int, length: int, order: str) -> list[int]:
    """Bit positions, value MSB first, in DBC numbering."""
    if order == "little":
        return [start + length - 1 - i for i in range(length)]
    out, pos = [], start
    for _ in range(length):
        out.append(pos)
        pos = pos + 15 if pos % 8 == 0 else pos - 1  # Motorola: MSB->LSB, then next byte's bit 7
    return out


@dataclass(frozen=True)
class FrameSpec:
    """One CAN frame: id, length, signals, rate limit and safe (neutral) values."""

    name: str = setting(kind=Str(min_len=1), doc="frame name")
    arbitration_id: int = setting(kind=Int(0, hex=True),
                                  doc="CAN id: 0..0x7FF, or 0..0x1FFFFFFF when extended")
    signals: tuple[SignalSpec, ...] = setting(kind=TableArray(SIGNAL_TABLE))
    extended: bool = setting(False, Bool(), "29-bit id")
    length: int = setting(8, Int(), "data bytes: 0..8, or 0..64 with fd")
    min_interval_s: float = setting(0.0, Float(), "least time between sends (>= 0); sooner "
                                    "actions are coalesced")
    safe: Mapping[str, float] | None = setting(None, AnyTable(),
                                               "signal values sent at close (neutral command)")
    fd: bool = setting(False, Bool(), "a CAN FD frame (needs fd = true on the bus)")

    def validate(self, where: str) -> None:
        max_id = EXT_ID_MAX if self.extended else STD_ID_MAX
        kind = "29-bit" if self.extended else "11-bit (set extended = true for 29-bit)"
        _check(
            isinstance(self.arbitration_id, int) and 0 <= self.arbitration_id <= max_id,
            f"{where}.arbitration_id",
            f"= {_hex(self.arbitration_id)} out of range 0x0..0x{max_id:X} for a {kind} id",
        )
        max_len = CANFD_MAX_LEN if self.fd else CAN_MAX_LEN
        _check(
            isinstance(self.length, int) and 0 <= self.length <= max_len,
            f"{where}.length",
            f"= {self.length!r} out of range 0..{max_len}",
        )
        _check(
            _num(f"{where}.min_interval_s", self.min_interval_s) >= 0,
            f"{where}.min_interval_s",
            f"= {self.min_interval_s} must be >= 0",
        )
        _check(bool(self.signals), f"{where}.signals", "is empty")
        used: dict[int, str] = {}
        for i, s in enumerate(self.signals):
            s.validate(f"{where}.signals[{i}]", self.length)
            for b in s.bits:
                _check(
                    b not in used,
                    f"{where}.signals[{i}]",
                    f"({s.name!r}) overlaps {used.get(b)!r} at bit {b}",
                )
                used[b] = s.name
        names = [s.name for s in self.signals]
        _check(len(set(names)) == len(names), f"{where}.signals", f"repeat a name: {names}")
        for k, v in (self.safe or {}).items():
            _check(k in names, f"{where}.safe", f"names {k!r}, not a signal of this frame")
            _num(f"{where}.safe.{k}", v)

    def pack(self, values: Mapping[str, float]) -> tuple[bytes, list[str]]:
        """Frame data for physical ``values`` and the names of the saturated signals."""
        buf, saturated = bytearray(self.length), []
        for s in self.signals:
            raw, sat = s.encode(values[s.name])
            s.pack_into(buf, raw)
            if sat:
                saturated.append(s.name)
        return bytes(buf), saturated


FRAME_TABLE = table_of(FrameSpec, "One CAN frame: id, length, signals, rate limit, safe values.")


@dataclass(frozen=True)
class CanSinkConfig:
    """The bus to open and the frames to send."""

    frames: tuple[FrameSpec, ...] = setting(kind=TableArray(FRAME_TABLE))
    interface: str = setting("socketcan", Str(min_len=1), "python-can interface")
    channel: str = setting("can0", Str(min_len=1), "python-can channel")
    bitrate: int | None = setting(None, Int(10_000, 1_000_000), "bus bitrate; unset: as set up")
    fd: bool = setting(False, Bool(), "open the bus for CAN FD")

    def __post_init__(self) -> None:
        check_object(CAN_TABLE, self, ["can"])
        _check(bool(self.frames), "can.frames", "is empty")
        seen: dict[tuple[int, bool], str] = {}
        for i, f in enumerate(self.frames):
            where = f"can.frames[{i}]"
            _check(not f.fd or self.fd, f"{where}.fd", "needs fd = true on the bus")
            f.validate(where)
            key = (f.arbitration_id, f.extended)
            _check(
                key not in seen,
                f"{where}.arbitration_id",
                f"= 0x{f.arbitration_id:X} is also used by frame {seen.get(key)!r}",
            )
            seen[key] = f.name


#: The ``[can]`` table of device.toml; its own checks name their place (``can.frames[0]``).
CAN_TABLE = dataclasses.replace(
    table_of(CanSinkConfig, "The CAN sink (`device.can_sink`): the bus and the frames sent."),
    located=True,
)


def can_config_from_mapping(table: Mapping[str, Any]) -> CanSinkConfig:
    """Build a config from a ``[can]`` table with ``[[can.frames]]`` and their ``signals``."""
    return CAN_TABLE.check(table, ["can"])


def load_can_config(path: str | Path) -> CanSinkConfig:
    """The ``[can]`` table of a device TOML file; the whole file is checked."""
    from device.config import load_device_config

    config = load_device_config(path).can
    if config is None:
        raise ConfigError(f"{path}: no [can] table")
    return config


def frames_from_dbc(path: str | Path, messages: Sequence[str]) -> tuple[FrameSpec, ...]:
    """Frame specs for the named messages of a DBC file (needs the optional ``cantools``)."""
    try:
        import cantools
    except ImportError:
        raise RuntimeError("reading DBC files needs cantools: pip install cantools") from None
    db = cantools.database.load_file(str(path))
    out = []
    for name in messages:
        m = db.get_message_by_name(name)
        signals = tuple(
            SignalSpec(
                name=s.name, start_bit=s.start, length=s.length,
                byte_order="little" if s.byte_order == "little_endian" else "big",
                signed=s.is_signed, scale=s.scale, offset=s.offset,
                minimum=s.minimum, maximum=s.maximum,
            )
            for s in m.signals
        )  # fmt: skip
        out.append(FrameSpec(name, m.frame_id, signals, extended=m.is_extended_frame,
                             length=m.length))  # fmt: skip
    return tuple(out)


@dataclass
class SinkStats:
    """Counters since the sink was opened."""

    sent: int = 0
    coalesced: int = 0
    error_frames: int = 0
    bus_off_events: int = 0
    saturated: dict[str, int] = field(default_factory=dict)


class _ErrorListener(can.Listener):
    def __init__(self, sink: CanSink) -> None:
        self.sink = sink

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.sink._on_error_frame(msg)

    def on_error(self, exc: Exception) -> None:
        log.warning("CAN receive failed: %s", exc)


@dataclass
class _FrameState:
    values: dict[str, float]
    last_sent: float = -math.inf
    pending: bool = False


class CanSink:
    """Sends actions as CAN frames and tracks the bus's error state.

    ``bus_factory`` opens the bus (default: ``can.Bus`` with the config's interface, channel
    and bitrate) and is called again by :meth:`recover`. ``clock`` is seconds, monotonic.
    """

    def __init__(
        self,
        config: CanSinkConfig,
        *,
        bus_factory: Callable[[], can.BusABC] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.stats = SinkStats()
        self._clock = clock
        self._factory = bus_factory or self._open_configured
        self._lock = threading.RLock()  # re-entered by a stop signal handler (release_all)
        self._state = BusState.ACTIVE
        self._frames = {
            f.name: _FrameState({s.name: s.initial for s in f.signals}) for f in config.frames
        }
        self._bus, self._notifier = self._open()

    def _open_configured(self) -> can.BusABC:
        kwargs: dict[str, Any] = {
            "interface": self.config.interface,
            "channel": self.config.channel,
        }
        if self.config.bitrate is not None:
            kwargs["bitrate"] = self.config.bitrate
        if self.config.fd:
            kwargs["fd"] = True
        return can.Bus(**kwargs)

    def _open(self) -> tuple[can.BusABC, can.Notifier]:
        try:
            bus = self._factory()
        except (can.CanError, OSError) as e:
            raise RuntimeError(
                f"cannot open CAN bus {self.config.interface}:{self.config.channel}: {e}"
            ) from e
        return bus, can.Notifier(bus, [_ErrorListener(self)], timeout=0.05)

    @property
    def state(self) -> BusState:
        """The bus state as the last error frame (or recover/close) left it."""
        with self._lock:
            return self._state

    def _on_error_frame(self, msg: can.Message) -> None:
        cls, data = msg.arbitration_id, bytes(msg.data)
        ctrl = data[1] if len(data) > 1 else 0
        with self._lock:
            self.stats.error_frames += 1
            if self._state is BusState.CLOSED:
                return
            if cls & CAN_ERR_BUSOFF:
                if self._state is not BusState.BUS_OFF:
                    self.stats.bus_off_events += 1
                self._state = BusState.BUS_OFF
            elif cls & CAN_ERR_RESTARTED or (cls & CAN_ERR_CRTL and ctrl & CAN_ERR_CRTL_ACTIVE):
                self._state = BusState.ACTIVE
            elif self._state is not BusState.BUS_OFF and cls & CAN_ERR_CRTL:
                if ctrl & CAN_ERR_CRTL_PASSIVE:
                    self._state = BusState.PASSIVE
                elif ctrl & CAN_ERR_CRTL_WARNING:
                    self._state = BusState.WARNING
            state = self._state
        log.warning("CAN error frame 0x%03X data=%s -> %s", cls, data.hex(), state.value)

    def _check_sendable(self) -> None:
        state = self.state
        if state is BusState.BUS_OFF:
            raise CanBusOffError(
                f"CAN bus {self.config.channel} is bus-off; call recover() to re-open it"
            )
        if state is BusState.CLOSED:
            raise RuntimeError("CAN sink is closed")

    @staticmethod
    def _value(action: Action, key: str | int) -> float | None:
        if isinstance(action, Mapping):
            return action.get(key) if isinstance(key, str) else None  # type: ignore[return-value]
        if isinstance(key, int) and key < len(action):
            return action[key]
        return None

    def send(self, action: Action) -> list[can.Message]:
        """Update the frames the action touches and send those due; returns what was sent.

        A mapping action is looked up by key, a sequence by index (per ``SignalSpec.action``).
        Signals the action does not mention keep their last (or initial) value.
        """
        self._check_sendable()
        now = self._clock()
        for f in self.config.frames:
            st = self._frames[f.name]
            touched = False
            for s in f.signals:
                v = self._value(action, s.name if s.action is None else s.action)
                if v is not None:
                    st.values[s.name] = float(v)
                    touched = True
            if touched:
                if st.pending:
                    self.stats.coalesced += 1  # the held values are replaced, never sent
                st.pending = True
        return self._flush(now)

    def poll(self) -> list[can.Message]:
        """Send held frames whose interval has elapsed; call it from the control loop."""
        self._check_sendable()
        return self._flush(self._clock())

    def _flush(self, now: float) -> list[can.Message]:
        sent = []
        for f in self.config.frames:
            st = self._frames[f.name]
            if st.pending and now - st.last_sent >= f.min_interval_s:
                sent.append(self._transmit(f, st.values))
                st.pending, st.last_sent = False, now
        return sent

    def _transmit(self, frame: FrameSpec, values: Mapping[str, float]) -> can.Message:
        data, saturated = frame.pack(values)
        for name in saturated:
            key = f"{frame.name}.{name}"
            self.stats.saturated[key] = self.stats.saturated.get(key, 0) + 1
        msg = can.Message(
            arbitration_id=frame.arbitration_id, is_extended_id=frame.extended,
            data=data, is_fd=frame.fd,
        )  # fmt: skip
        try:
            self._bus.send(msg, timeout=0.1)
        except can.CanError as e:
            raise RuntimeError(f"CAN send of {frame.name} (0x{frame.arbitration_id:X}): {e}") from e
        self.stats.sent += 1
        return msg

    def recover(self) -> None:
        """Re-open the bus after bus-off (or any error); the state becomes ACTIVE."""
        self._shutdown_bus()
        self._bus, self._notifier = self._open()
        with self._lock:
            self._state = BusState.ACTIVE

    def _shutdown_bus(self) -> None:
        self._notifier.stop(timeout=1.0)
        self._bus.shutdown()

    def send_safe(self) -> list[can.Message]:
        """Send every frame's safe values now, whatever its rate limit; they become the
        frames' current values."""
        self._check_sendable()
        sent = []
        for f in self.config.frames:
            if f.safe is not None:
                st = self._frames[f.name]
                st.values.update(f.safe)
                sent.append(self._transmit(f, st.values))
                st.pending, st.last_sent = False, self._clock()
        return sent

    def close(self) -> list[can.Message]:
        """Send every frame's safe values (unless bus-off), then shut the bus down."""
        sent: list[can.Message] = []
        if self.state is BusState.CLOSED:
            return sent
        try:
            if self.state is BusState.BUS_OFF:
                log.error("CAN bus-off at close: safe frames not sent")
            else:
                sent = self.send_safe()
        finally:
            with self._lock:
                self._state = BusState.CLOSED
            self._shutdown_bus()
        return sent

    def __enter__(self) -> CanSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class CanActionSink(ActionSink):
    """The ``can`` plug-in of the run loop: a :class:`CanSink` that never stops the loop.

    Each decision sends its frames, then any held ones whose interval has passed (``sent``
    counts the frames, ``safe_sent`` the neutral ones of ``release_all``). On bus-off
    the action is not sent (counted in ``not_sent_bus_off``) and the bus is re-opened at most
    once per ``recover_interval_s`` (counted in ``recoveries``), so a controller that comes
    back is used again without a restart. ``release_all`` sends every frame's ``safe`` values
    (the neutral command); ``close`` does that and shuts the bus down.
    """

    name = "can"

    def __init__(self, sink: CanSink, *, recover_interval_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.sink = sink
        self.recover_interval_s = recover_interval_s
        self._clock = clock
        self._last_recover = -math.inf
        self.sent = 0
        self.safe_sent = 0
        self.recoveries = 0
        self.not_sent_bus_off = 0
        self.errors = 0

    def send(self, action: Any) -> None:
        if self.sink.state is BusState.BUS_OFF and not self._try_recover():
            self.not_sent_bus_off += 1
            return
        try:
            self.sent += len(self.sink.send(self._as_action(action)))
            self.sink.poll()
        except CanBusOffError:
            self.not_sent_bus_off += 1
        except RuntimeError as exc:  # a failed bus write: counted, the loop goes on
            log.warning("%s", exc)
            self.errors += 1

    def _try_recover(self) -> bool:
        now = self._clock()
        if now - self._last_recover < self.recover_interval_s:
            return False
        self._last_recover = now
        try:
            self.sink.recover()
        except RuntimeError as exc:
            log.warning("CAN bus-off recovery failed: %s", exc)
            return False
        self.recoveries += 1
        log.info("CAN bus %s re-opened after bus-off", self.sink.config.channel)
        return True

    @staticmethod
    def _as_action(action: Any) -> Action:
        if isinstance(action, Mapping):
            return action
        values = getattr(action, "tolist", lambda: action)()
        return [values] if isinstance(values, int | float) else list(values)

    def release_all(self) -> None:
        if self.sink.state in (BusState.BUS_OFF, BusState.CLOSED):
            return
        try:
            self.safe_sent += len(self.sink.send_safe())
        except (CanBusOffError, RuntimeError) as exc:
            log.warning("CAN release: %s", exc)

    def close(self) -> None:
        self.sink.close()

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent, "safe_sent": self.safe_sent, "recoveries": self.recoveries,
                "not_sent_bus_off": self.not_sent_bus_off, "errors": self.errors,
                "bus_off_events": self.sink.stats.bus_off_events}


def open_can_action_sink(cfg: Any) -> CanActionSink:
    """The ``can`` sink of a DeviceConfig: its ``[can]`` bus and frames."""
    return CanActionSink(CanSink(cfg.can))
