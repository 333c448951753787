"""Splitting received bytes into packets: incrementally on streams, whole on datagrams."""

from __future__ import annotations

from .errors import ProtocolError
from .packets import HEADER, HEADER_SIZE, MAX_PAYLOAD, Packet, check_header, decode_payload


def _checked_limit(max_payload: int) -> int:
    if not 0 < max_payload <= MAX_PAYLOAD:
        raise ValueError(f"max_payload {max_payload} is not in 1..{MAX_PAYLOAD}")
    return max_payload


class StreamDecoder:
    """Turns arbitrary chunks of a byte stream into whole packets.

    ``feed`` returns the packets completed by a chunk and keeps any partial packet for
    the next call. A header is checked as soon as its 5 bytes arrive, so an oversized
    or unknown packet fails before its payload is buffered: between calls the decoder
    never holds more than ``HEADER_SIZE + max_payload`` bytes. After a ProtocolError the
    stream cannot be resynchronised; every later ``feed`` raises the same error.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self.max_payload = _checked_limit(max_payload)
        self.limit_name = "max_payload"
        """How errors name ``max_payload``."""
        self.peak_pending = 0
        """The most bytes of a partial packet held between two ``feed`` calls."""
        self._buffer = bytearray()
        self._failure: ProtocolError | None = None

    def set_limit(self, max_payload: int, name: str = "max_payload") -> None:
        """Change the payload limit for headers not yet checked; ``name`` is used in errors."""
        self.max_payload = _checked_limit(max_payload)
        self.limit_name = name

    @property
    def pending(self) -> int:
        """Bytes held of a packet that has not completely arrived."""
        return len(self._buffer)

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Packet]:
        """The packets completed by ``chunk``, in order."""
        if self._failure is not None:
            raise self._failure
        try:
            if not self._buffer and type(chunk) is bytes:
                packets = self._decode_chunk(chunk)
            else:
                self._buffer += chunk
                packets = self._drain_buffer()
        except ProtocolError as exc:
            self._failure = exc
            self._buffer = bytearray()
            raise
        if len(self._buffer) > self.peak_pending:
            self.peak_pending = len(self._buffer)
        return packets

    def _decode_chunk(self, chunk: bytes) -> list[Packet]:
        # An immutable chunk can back the decoded arrays directly: no copy.
        view = memoryview(chunk)
        packets, offset = self._split(view, copy=False)
        if offset < len(chunk):
            self._buffer += view[offset:]
        return packets

    def _drain_buffer(self) -> list[Packet]:
        # The buffer is resized below, so payloads are copied out before that.
        with memoryview(self._buffer) as view:
            packets, offset = self._split(view, copy=True)
        del self._buffer[:offset]
        return packets

    def _split(self, view: memoryview, copy: bool) -> tuple[list[Packet], int]:
        packets: list[Packet] = []
        offset = 0
        size = len(view)
        max_payload = self.max_payload
        while size - offset >= HEADER_SIZE:
            ptype, length = HEADER.unpack_from(view, offset)
            check_header(ptype, length, max_payload, self.limit_name)
            end = offset + HEADER_SIZE + length
            if end > size:
                break
            payload = view[offset + HEADER_SIZE : end]
            packets.append(decode_payload(ptype, bytes(payload) if copy else payload))
            offset = end
        return packets, offset


def decode_datagram(
    datagram: bytes | memoryview, max_payload: int = MAX_PAYLOAD, limit_name: str = "max_payload"
) -> Packet:
    """The single packet a datagram carries; its length must match the header exactly.

    ``limit_name`` names ``max_payload`` in the error raised for a longer payload.
    """
    if len(datagram) < HEADER_SIZE:
        raise ProtocolError(
            f"datagram length {len(datagram)} is shorter than header size {HEADER_SIZE}"
        )
    ptype, length = HEADER.unpack_from(datagram)
    check_header(ptype, length, max_payload, limit_name)
    if length != len(datagram) - HEADER_SIZE:
        raise ProtocolError(
            f"datagram payload length {len(datagram) - HEADER_SIZE} does not match "
            f"header length {length}"
        )
    return decode_payload(ptype, memoryview(datagram)[HEADER_SIZE:])
