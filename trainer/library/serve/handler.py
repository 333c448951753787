"""What a policy server serves: the handler interface and the per-session record.

A ``Handler`` answers the DATA packets of every session. The server (``PolicyServer``)
opens a ``Session`` when a peer sends its first DATA, passes it to ``handle`` with each
packet and closes it when the peer goes away; the handler keeps whatever it needs between
packets in ``Session.state``, which ``open`` returns.

A plain ``Handler`` answers in ``handle``: it returns the action value (sent back as ACTION)
or None (nothing sent; a handler that answers on its own schedule uses ``Session.send``).
A ``BatchHandler`` instead turns each packet into an item (``prepare``) and answers many
items in one call (``run_batch``); the server's batcher decides which items go together.

A handler rejects a bad packet by raising ``ValueError``: the server answers ERROR MALFORMED
with the message and ends that session (``Refused``, a ValueError: ERROR BUNDLE_REFUSED, which a
device does not retry); any other exception is ERROR INTERNAL. Before a peer's first packet,
``admit`` may refuse it (its announced encoder bundle is not the served run's) in one line.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from bridge import BundleClaim, Data, ErrorCode, Packet, ServerSession


class Refused(ValueError):
    """A peer whose setup cannot work with what is served (its feature maps are not the
    served encoder's): ERROR BUNDLE_REFUSED with the message, and the device stops."""

    code = ErrorCode.BUNDLE_REFUSED


@dataclass(eq=False)
class Session:
    """One connected peer as handlers see it."""

    bridge: ServerSession
    state: Any = None
    requests: int = 0

    @property
    def device_id(self) -> str | None:
        """The id the peer authenticated as."""
        return self.bridge.device_id

    @property
    def peer(self) -> str:
        """The peer's address."""
        return self.bridge.peer

    @property
    def closed(self) -> bool:
        """Whether the peer has gone away."""
        return self.bridge.closed

    def send(self, packet: Packet) -> None:
        """Send ``packet`` to the peer now (dropped once it has gone)."""
        self.bridge.send(packet)

    def fail(self, code: ErrorCode, message: str) -> None:
        """Send ERROR(code, message) and end the session."""
        self.bridge.fail(code, message)


@runtime_checkable
class Handler(Protocol):
    """Answers DATA packets, one at a time."""

    kind: str = "handler"
    """Short name for metrics and the ready line (``heads``, ``calf``, ``graph``)."""

    def open(self, session: Session) -> Any:
        """A new peer: returns its initial ``Session.state``."""
        return None

    def close(self, session: Session) -> None:
        """The peer has gone: release what ``session.state`` holds."""
        return None

    def admit(self, device_id: str, peer: str, bundle: BundleClaim | None) -> str | None:
        """Before ACCEPT: None to accept the authenticated peer, or the one-line reason it is
        refused (ERROR BUNDLE_REFUSED); ``bundle`` is what its HELLO announced (None: none)."""
        return None

    @abstractmethod
    def handle(self, session: Session, data: Data) -> Any:
        """The action value answering ``data``, or None to send nothing now."""

    def describe(self) -> dict[str, Any]:
        """What is served, for the ready line (JSON-serialisable)."""
        return {}

    def summary(self) -> dict[str, Any]:
        """Handler-specific figures added to each metrics summary (JSON-serialisable)."""
        return {}


@runtime_checkable
class BatchHandler(Handler, Protocol):
    """Answers DATA packets in batches: ``prepare`` each, then ``run_batch`` many at once."""

    @abstractmethod
    def prepare(self, session: Session, data: Data) -> Any:
        """Check ``data`` and turn it into one batch item (ValueError rejects it)."""

    @abstractmethod
    def run_batch(self, items: list[Any]) -> list[Any]:
        """The action value for each item, in order."""

    def handle(self, session: Session, data: Data) -> Any:
        """One packet alone: a batch of one."""
        return self.run_batch([self.prepare(session, data)])[0]
