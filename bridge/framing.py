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
    or unknown packet fails before its payload is buffered. After a ProtocolError the
    stream cannot be resynchronised; every later ``feed`` raises the same error.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self.max_payload = _checked_limit(max_payload)
        self._buffer = bytearray()
        self._failure: ProtocolError | None = None

    @property
    def pending(self) -> int:
        """Bytes held of a packet that has not completely arrived."""
        return len(self._buffer)

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Packet]:
        """The packets completed by ``chunk``, in order."""
        if self._failure is not None:
            raise self._failure
        try:
            if self._buffer:
                self._buffer += chunk
                return self._drain_buffer()
            if type(chunk) is bytes:
                return self._decode_chunk(chunk)
            self._buffer += chunk
            return self._drain_buffer()
        except ProtocolError as exc:
            self._failure = exc
            self._buffer = bytearray()
            raise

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
            check_header(ptype, length, max_payload)
            end = offset + HEADER_SIZE + length
            if end > size:
                break
            payload = view[offset + HEADER_SIZE : end]
            packets.append(decode_payload(ptype, bytes(payload) if copy else payload))
            offset = end
        return packets, offset


def decode_datagram(datagram: bytes | memoryview, max_payload: int = MAX_PAYLOAD) -> Packet:
    """The single packet a datagram carries; its length must match the header exactly."""
    if len(datagram) < HEADER_SIZE:
        raise ProtocolError(
            f"datagram length {len(datagram)} is shorter than header size {HEADER_SIZE}"
        )
    ptype, length = HEADER.unpack_from(datagram)
    check_header(ptype, length, max_payload)
    if length != len(datagram) - HEADER_SIZE:
        raise ProtocolError(
            f"datagram payload length {len(datagram) - HEADER_SIZE} does not match "
            f"header length {length}"
        )
    return decode_payload(ptype, memoryview(datagram)[HEADER_SIZE:])
