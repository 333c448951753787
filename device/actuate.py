"""Action sinks: where the device puts each decision, behind one interface.

An :class:`ActionSink` takes actions (:meth:`~ActionSink.send`), lets go of everything it holds
(:meth:`~ActionSink.release_all`: keys and buttons up, a neutral CAN command) and closes. The
run loop opens one by the ``[actuator] type`` of device.toml from :data:`SINKS`, the way PiKVM
picks its HID plug-in: ``hid`` (the USB gadget), ``can`` (a CAN bus, see
:mod:`device.can_sink`) or ``log`` (log lines only). A plug-in is registered by name with
:func:`register_sink` as ``"module:factory"``, imported only when chosen, so a sink's library
(python-can) is needed only where it is used; the factory takes the whole DeviceConfig. A
registered name is at once a valid ``[actuator] type`` (``device.config.SINK_TYPES``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from abc import abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from device.entry_points import resolve
from device.hid.gadget import HidGadgetWriter, SendResult
from device.hid.mapping import (  # noqa: F401  (MAPPINGS re-exported)
    MAPPINGS,
    AbsolutePointerMapping,
    WindowMove,
    make_mapping,
)
from device.hid.reports import Report, releases

if TYPE_CHECKING:
    from device.config import DeviceConfig

log = logging.getLogger(__name__)


@runtime_checkable
class ActionSink(Protocol):
    """Where actions go. ``send`` must not block the control loop and must not raise for a
    link that is down (count it instead); ``release_all`` and ``close`` may be called more
    than once, and from a signal handler."""

    name = "sink"

    @abstractmethod
    def send(self, action: Any) -> None:
        """Act on one decision."""

    def release_all(self) -> None:  # noqa: B027  (a sink that holds nothing needs nothing)
        """Let go of everything held (keys, buttons, a moving actuator)."""

    def close(self) -> None:  # noqa: B027
        """Release everything and free the sink's resources."""

    def follow_window(self, move: WindowMove) -> None:  # noqa: B027  (nothing aims at the screen)
        """The task's window moved on the host's screen (or the screen changed mode): a sink
        whose actions are screen positions aims them at the window where it is now."""

    def counters(self) -> dict[str, int]:
        """What happened to the actions, for the run summary."""
        return {}


@dataclass
class CallbackSink(ActionSink):
    """Calls ``callback(action)``: an in-process consumer (tests, emulation loops)."""

    callback: Callable[[Any], Any]
    name = "callback"

    def send(self, action: Any) -> None:
        self.callback(action)


class LogSink(ActionSink):
    """Logs each action, sends nothing (``type = "log"``)."""

    name = "log"

    def send(self, action: Any) -> None:
        log.debug("action %s", action)  # per decision: DEBUG only, never to the card at INFO


def as_sink(sink: ActionSink | Callable[[Any], Any]) -> ActionSink:
    """``sink`` itself, or a plain callable wrapped in a :class:`CallbackSink`."""
    return sink if isinstance(sink, ActionSink) else CallbackSink(sink)


#: How long a tap is held by default: two frames of a 60 Hz host, so a game that reads the
#: keyboard's state once a frame sees the key down in at least one frame.
DEFAULT_TAP_HOLD_S = 2 / 60
TAP_HOLD_MAX_S = 1.0
#: How soon a kept release is tried again when the host's polling period is not known, and
#: the longest wait between tries while the host does not poll at all.
RELEASE_RETRY_S, RELEASE_RETRY_MAX_S = 0.005, 0.1


def split_tap(reports: Sequence[Report]) -> tuple[list[Report], list[Report]]:
    """The reports of one action, cut before the first one that lets go of something the
    report before it holds (a tap's release): (sent now, sent once the tap has been held)."""
    for i in range(1, len(reports)):
        if releases(reports[i - 1], reports[i]):
            return list(reports[:i]), list(reports[i:])
    return list(reports), []


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


@dataclass
class HidActionSink(ActionSink):
    """Turns each action into HID reports through `mapping` and writes them to the gadget.

    A tap (an action whose reports press and then release, such as the ``keys`` mapping's
    key down + key up) is held ``tap_hold_s`` before its release is sent: back to back, the
    two reports reach the host about one poll apart (1 ms at high speed) and a game that
    reads the keyboard once a frame misses the key. Inside a running event loop the release is
    scheduled on the loop (``call_later``), so ``send`` never blocks the control loop; the
    next action, :meth:`release_all` or :meth:`close` sends a release still waiting at once,
    first. Without a running loop ``send`` sleeps for the hold. ``tap_hold_s = 0`` sends the
    reports back to back.

    A release the host did not take within the writer's budget is kept by the writer and
    tried again from a timer (backing off up to ``RELEASE_RETRY_MAX_S``) until it is through
    or the host is gone; and while a loop runs, the writer drains the host's LED reports
    whenever there is one (:meth:`HidGadgetWriter.watch`).
    """

    mapping: Callable[[object], list]
    writer: HidGadgetWriter
    results: dict[str, int] = field(default_factory=dict)
    tap_hold_s: float = DEFAULT_TAP_HOLD_S
    name = "hid"

    def __post_init__(self) -> None:
        t = self.tap_hold_s
        if isinstance(t, bool) or not isinstance(t, int | float) or not (
                math.isfinite(t) and 0 <= t <= TAP_HOLD_MAX_S):
            raise ValueError(f"tap_hold_s = {t!r}: expected a number of seconds "
                             f"0..{TAP_HOLD_MAX_S:g}")
        self._tap: asyncio.TimerHandle | None = None
        self._tap_rest: list[Report] = []
        self._retry: asyncio.TimerHandle | None = None
        self._retry_delay_s = RELEASE_RETRY_S
        self._closed = False

    def follow_window(self, move: WindowMove) -> None:
        """An absolute pointer's positions follow the task's window (`WindowMove`)."""
        if isinstance(self.mapping, AbsolutePointerMapping):
            self.mapping = replace(self.mapping, window=move)

    def send(self, action: object) -> None:
        reports = self.mapping(action)  # a bad action is refused before anything is sent
        loop = _running_loop()
        if loop is not None:
            self.writer.watch(loop)
        self._finish_tap()  # a tap still held lets go first
        now, rest = split_tap(reports) if self.tap_hold_s > 0 else (list(reports), [])
        for report in now:
            self._count(self.writer.send(report))
        if rest and loop is None:
            time.sleep(self.tap_hold_s)
            for report in rest:
                self._count(self.writer.send(report))
        elif rest:
            self._tap_rest = rest
            self._tap = loop.call_later(self.tap_hold_s, self._finish_tap)
        self._arm_retry(loop)

    __call__ = send

    @property
    def leds(self):
        """The host's keyboard LED state (a KeyboardLeds), or None (see HidGadgetWriter.leds)."""
        return self.writer.leds

    @property
    def tap_pending(self) -> bool:
        """Whether a tap is being held (its release not sent yet)."""
        return bool(self._tap_rest)

    def release_all(self) -> None:
        self._cancel_tap()
        self._cancel_retry()
        result = self.writer.release_all()
        if result is not None:
            self._count(result)
        loop = _running_loop()
        if loop is not None and not self._closed:
            # Safe from a signal handler too: the loop does the rest on its own turn.
            loop.call_soon_threadsafe(self._after_release, loop)

    def close(self) -> None:
        self.release_all()
        self._closed = True
        self.writer.close()

    def counters(self) -> dict[str, int]:
        out = dict(self.results)
        stats = self.writer.stats
        for key in ("releases_dropped", "releases_resent"):
            if getattr(stats, key):
                out[key] = getattr(stats, key)
        return out

    def _count(self, result: SendResult) -> None:
        self.results[result.name] = self.results.get(result.name, 0) + 1

    def _finish_tap(self) -> None:
        """Send the held tap's release now (the timer's callback, or ahead of what follows)."""
        if self._tap is not None:
            self._tap.cancel()
            self._tap = None
        rest, self._tap_rest = self._tap_rest, []
        for report in rest:
            self._count(self.writer.send(report))
        if rest:
            self._arm_retry(_running_loop())

    def _cancel_tap(self) -> None:
        if self._tap is not None:
            self._tap.cancel()
            self._tap = None
        self._tap_rest = []

    def _after_release(self, loop: asyncio.AbstractEventLoop) -> None:
        if not self._closed:
            self.writer.watch(loop)
            self._arm_retry(loop)

    def _arm_retry(self, loop: asyncio.AbstractEventLoop | None) -> None:
        if self.writer.pending_release is None:
            self._retry_delay_s = self.writer.poll_interval_s or RELEASE_RETRY_S
            return
        if loop is None or self._retry is not None or self._closed:
            return
        self._retry = loop.call_later(self._retry_delay_s, self._retry_release, loop)

    def _retry_release(self, loop: asyncio.AbstractEventLoop) -> None:
        self._retry = None
        if self._tap_rest:
            return  # the tap's own release follows and supersedes it
        if self.writer.retry_pending() is SendResult.SENT:
            self._count(SendResult.SENT)
        else:
            self._retry_delay_s = min(self._retry_delay_s * 2, RELEASE_RETRY_MAX_S)
        self._arm_retry(loop)

    def _cancel_retry(self) -> None:
        if self._retry is not None:
            self._retry.cancel()
            self._retry = None


def open_hid_sink(cfg: DeviceConfig) -> HidActionSink:
    """The ``hid`` sink: the mapping's function written to its gadget node, each report given
    two of the host's polls (from the UDC's speed and f_hid's bInterval) to be taken, each tap
    held ``[actuator] tap_ms``."""
    from device.hid import timing
    from device.hid.gadget import open_node

    a = cfg.actuator
    options = {"button": a.button} if a.mapping == "absolute" else {}
    mapping = make_mapping(a.mapping, **options)
    node = cfg.hid_node()
    read = bool(mapping.function.output_report_length)
    udc = cfg.gadget_or_default().udc
    writer = HidGadgetWriter(mapping.function, open_node(node, read),
                             poll_interval_s=lambda: timing.gadget_poll_interval_s(udc))
    return HidActionSink(mapping, writer, tap_hold_s=a.tap_ms / 1e3)


def open_log_sink(cfg: DeviceConfig) -> LogSink:
    """The ``log`` sink."""
    return LogSink()


#: ``[actuator] type`` -> ``"module:factory"``; the factory takes the DeviceConfig.
SINKS: dict[str, str] = {
    "hid": "device.actuate:open_hid_sink",
    "can": "device.can_sink:open_can_action_sink",
    "log": "device.actuate:open_log_sink",
}


def register_sink(name: str, target: str) -> None:
    """Add (or replace) the sink plug-in ``name``: ``target`` is ``"module:factory"``. A new
    name is at once a valid ``[actuator] type`` (the schema's choices are these names)."""
    if not name or not isinstance(name, str):
        raise ValueError(f"register_sink: name = {name!r}: expected a non-empty string")
    SINKS[name] = target


def _resolve(registry: dict[str, str], what: str, name: str) -> Callable[..., Any]:
    if name not in registry:
        raise ValueError(f"{what} = {name!r}: must be one of {', '.join(registry)}")
    return resolve(registry[name])


def open_sink(cfg: DeviceConfig) -> ActionSink:
    """The sink named by ``[actuator] type``."""
    return _resolve(SINKS, "[actuator] type", cfg.actuator.type)(cfg)
