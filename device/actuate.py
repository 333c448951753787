"""Action sinks: where the device puts each decision, behind one interface.

An :class:`ActionSink` takes actions (:meth:`~ActionSink.send`), lets go of everything it holds
(:meth:`~ActionSink.release_all`: keys and buttons up, a neutral CAN command) and closes. The
run loop opens one by the ``[actuator] type`` of device.toml from :data:`SINKS`, the way PiKVM
picks its HID plug-in: ``hid`` (the USB gadget), ``can`` (a CAN bus, see
:mod:`device.can_sink`) or ``log`` (log lines only). A plug-in is registered by name with
:func:`register_sink` as ``"module:factory"``, imported only when chosen, so a sink's library
(python-can) is needed only where it is used; the factory takes the whole DeviceConfig.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from device.hid.gadget import HidGadgetWriter, SendResult
from device.hid.mapping import (
    AbsolutePointerMapping,
    DiscreteKeyMapping,
    KeyChordMapping,
    RelativeNudgeMapping,
)

if TYPE_CHECKING:
    from device.config import DeviceConfig

log = logging.getLogger(__name__)


class ActionSink:
    """Where actions go. ``send`` must not block the control loop and must not raise for a
    link that is down (count it instead); ``release_all`` and ``close`` may be called more
    than once, and from a signal handler."""

    name = "sink"

    def send(self, action: Any) -> None:
        """Act on one decision."""
        raise NotImplementedError

    def release_all(self) -> None:  # noqa: B027  (a sink that holds nothing needs nothing)
        """Let go of everything held (keys, buttons, a moving actuator)."""

    def close(self) -> None:  # noqa: B027
        """Release everything and free the sink's resources."""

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
        log.info("action %s", action)


def as_sink(sink: ActionSink | Callable[[Any], Any]) -> ActionSink:
    """``sink`` itself, or a plain callable wrapped in a :class:`CallbackSink`."""
    return sink if isinstance(sink, ActionSink) else CallbackSink(sink)


MAPPINGS: dict[str, type] = {m.name: m for m in (DiscreteKeyMapping, RelativeNudgeMapping,
                                                 AbsolutePointerMapping, KeyChordMapping)}


def make_mapping(name: str, **options: Any):
    """One of `MAPPINGS` by name (ValueError listing the names); ``options`` go to it."""
    if name not in MAPPINGS:
        raise ValueError(f"mapping = {name!r}: must be one of {', '.join(MAPPINGS)}")
    return MAPPINGS[name](**options)


@dataclass
class HidActionSink(ActionSink):
    """Turns each action into HID reports through `mapping` and writes them to the gadget."""

    mapping: Callable[[object], list]
    writer: HidGadgetWriter
    results: dict[str, int] = field(default_factory=dict)
    name = "hid"

    def send(self, action: object) -> None:
        for report in self.mapping(action):
            self._count(self.writer.send(report))

    __call__ = send

    @property
    def leds(self):
        """The host's keyboard LED state (a KeyboardLeds), or None (see HidGadgetWriter.leds)."""
        return self.writer.leds

    def release_all(self) -> None:
        result = self.writer.release_all()
        if result is not None:
            self._count(result)

    def close(self) -> None:
        self.release_all()
        self.writer.close()

    def counters(self) -> dict[str, int]:
        return dict(self.results)

    def _count(self, result: SendResult) -> None:
        self.results[result.name] = self.results.get(result.name, 0) + 1


def open_hid_sink(cfg: DeviceConfig) -> HidActionSink:
    """The ``hid`` sink: the mapping's function written to its gadget node."""
    from device.hid.gadget import open_node

    a = cfg.actuator
    options = {"button": a.button} if a.mapping == "absolute" else {}
    mapping = make_mapping(a.mapping, **options)
    node = cfg.hid_node()
    read = bool(mapping.function.output_report_length)
    return HidActionSink(mapping, HidGadgetWriter(mapping.function, open_node(node, read)))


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
    """Add (or replace) the sink plug-in ``name``: ``target`` is ``"module:factory"``."""
    SINKS[name] = target


def _resolve(registry: dict[str, str], what: str, name: str) -> Callable[..., Any]:
    if name not in registry:
        raise ValueError(f"{what} = {name!r}: must be one of {', '.join(registry)}")
    module, _, attr = registry[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def open_sink(cfg: DeviceConfig) -> ActionSink:
    """The sink named by ``[actuator] type``."""
    return _resolve(SINKS, "[actuator] type", cfg.actuator.type)(cfg)
