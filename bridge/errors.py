"""Error codes carried in ERROR packets and the exceptions the bridge raises."""

from __future__ import annotations

from enum import IntEnum


class ErrorCode(IntEnum):
    """Reason codes of an ERROR packet (u16 on the wire)."""

    MALFORMED = 1
    """A packet's bytes do not follow the layout (truncated, garbled, bad field value)."""
    OVERSIZED = 2
    """A payload length exceeds the receiver's max_payload."""
    UNKNOWN_TYPE = 3
    """The header names a packet type this protocol version does not define."""
    UNSUPPORTED_VERSION = 4
    """HELLO carried a protocol version the receiver does not speak."""
    AUTH_FAILED = 5
    """The challenge response did not verify (wrong key, unknown device, replayed nonce)."""
    UNEXPECTED_PACKET = 6
    """A well-formed packet arrived in a state where it is not allowed."""
    TIMEOUT = 7
    """The peer did not authenticate, or stayed silent, for too long."""
    INTERNAL = 8
    """The receiver failed while handling a valid packet."""
    BUNDLE_REFUSED = 9
    """The device's encoder bundle is not the one the served policy was trained with (its
    encoder hash or its feature map shape differs): a retry with the same bundle cannot help."""


FINAL_CODES = frozenset({ErrorCode.AUTH_FAILED, ErrorCode.UNSUPPORTED_VERSION,
                         ErrorCode.BUNDLE_REFUSED})
"""ERROR codes that no retry with the same device settings can mend (a wrong key or device id,
a protocol version the server does not speak, a refused bundle): a client stops on them."""


class ProtocolError(ValueError):
    """Bytes or values that break the wire protocol.

    The message names the field, the offending value and the limit, e.g.
    ``payload length 20000000 exceeds max_payload 16777216``. ``code`` is the
    ERROR code a server answers with.
    """

    def __init__(self, message: str, code: ErrorCode = ErrorCode.MALFORMED) -> None:
        super().__init__(message)
        self.code = code


class RemoteError(Exception):
    """The peer sent an ERROR packet (for example a failed authentication)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(f"peer error {code_name(code)}: {message}")
        self.code = code
        self.message = message

    @property
    def final(self) -> bool:
        """Whether no retry with the same settings can mend it (``FINAL_CODES``)."""
        return self.code in FINAL_CODES


class AccessRefused(ConnectionError):
    """The far end refused this peer's credentials before any packet (a hub's "Authorization
    Violation" for an NKey it does not know): retrying with the same ones cannot succeed."""


class ConnectionClosed(ConnectionError):
    """The connection ended; no further packets will arrive."""


def code_name(code: int) -> str:
    """The symbolic name of an error code, or the number for codes this version lacks."""
    try:
        return ErrorCode(code).name
    except ValueError:
        return str(code)
