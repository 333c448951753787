"""Streaming I/O on a V4L2 capture node: mmap buffers, and the freshest frame within a timeout.

What a capture loop on a real bridge needs and a plain frame iterator does not give:

- **Never block without a bound.** :meth:`MmapStream.wait` selects on the video node and the
  node that carries events (the bridge's subdevice, or the video node itself) together, with a
  timeout: a stream that stopped (tc358743 stops it on unplug, then queues the source-change
  event) wakes the reader through the event, and one that stalled without an event wakes it
  through the timeout.
- **The freshest frame.** With at least three buffers the driver always has one to fill while
  the reader holds one; :meth:`MmapStream.take_freshest` dequeues every filled buffer there is
  (``VIDIOC_DQBUF`` on a non-blocking node until ``EAGAIN``), queues all but the newest back at
  once and hands out the newest, so a frame is never a period or two old because older ones
  were queued first. Those skipped count as dropped.
- **One copy.** The newest buffer is given to a converter as a view of its mmap memory (the
  converter makes the one copy, cutting line padding out as it goes) and queued back after.

The node is opened ``O_NONBLOCK``; every call here is a plain ioctl that returns at once, so
the only wait is :meth:`MmapStream.wait`'s select, meant to be run off the event loop's thread.
"""

from __future__ import annotations

import errno
import mmap
import select
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")

#: Buffers asked for: one being filled, one held by the reader, one spare (the driver may
#: give more; vb2 raises the count to the queue's min_buffers_needed).
DEFAULT_BUFFERS = 4


@dataclass(frozen=True)
class Wake:
    """Why :meth:`MmapStream.wait` returned: a frame is ready, an event is pending, or the
    timeout passed with neither."""

    frame: bool
    event: bool

    @property
    def timed_out(self) -> bool:
        return not (self.frame or self.event)


class MmapStream:
    """``count`` mmap buffers on the open capture node `fd` (linuxpy's V4L2 module `v4l2`
    gives the structures and ioctl numbers), started with :meth:`start`."""

    def __init__(self, v4l2: Any, fd: int, count: int = DEFAULT_BUFFERS) -> None:
        if count < 3:
            raise ValueError(f"buffers = {count}: at least 3 keep a fresh frame (one filling, "
                             "one being read, one spare)")
        self._v4l2 = v4l2
        self.fd = fd
        self.count = count
        self._maps: list[mmap.mmap] = []
        self.streaming = False

    def _buffer(self, index: int = 0) -> Any:
        v4l2 = self._v4l2
        buff = v4l2.raw.v4l2_buffer()
        buff.type = v4l2.BufferType.VIDEO_CAPTURE
        buff.memory = v4l2.Memory.MMAP
        buff.index = index
        return buff

    def start(self) -> None:
        """Allocate and map the buffers, queue them all, and start streaming."""
        v4l2 = self._v4l2
        capture, memory = v4l2.BufferType.VIDEO_CAPTURE, v4l2.Memory.MMAP
        granted = v4l2.request_buffers(self.fd, capture, memory, self.count).count
        try:
            for index in range(granted):
                buff = self._buffer(index)
                v4l2.ioctl(self.fd, v4l2.IOC.QUERYBUF, buff)
                self._maps.append(mmap.mmap(self.fd, buff.length, mmap.MAP_SHARED,
                                            mmap.PROT_READ, offset=buff.m.offset))
            for index in range(granted):
                v4l2.ioctl(self.fd, v4l2.IOC.QBUF, self._buffer(index))
            v4l2.stream_on(self.fd, capture)
        except BaseException:
            self.stop()
            raise
        self.streaming = True

    def wait(self, timeout_s: float, event_fds: Sequence[int] = ()) -> Wake:
        """Wait at most `timeout_s` for a filled buffer or a pending event on the video node
        or any of `event_fds` (V4L2 signals an event as POLLPRI: select's exceptional set)."""
        watch = [self.fd, *event_fds]
        readable, _, exceptional = select.select([self.fd], [], watch, timeout_s)
        return Wake(frame=bool(readable), event=bool(exceptional))

    def _dequeue(self) -> Any | None:
        buff = self._buffer()
        try:
            self._v4l2.ioctl(self.fd, self._v4l2.IOC.DQBUF, buff)
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                return None
            raise
        return buff

    def take_freshest(self, convert: Callable[[memoryview, int], T]) -> tuple[T, int, int] | None:
        """The newest filled buffer given to `convert` (its memory and bytes used), with its
        driver sequence number and the number of older filled buffers skipped; None when no
        buffer is filled. Every buffer is queued back before this returns."""
        v4l2 = self._v4l2
        newest = None
        skipped = 0
        while (buff := self._dequeue()) is not None:
            if newest is not None:
                v4l2.ioctl(self.fd, v4l2.IOC.QBUF, self._buffer(newest.index))
                skipped += 1
            newest = buff
        if newest is None:
            return None
        try:
            with memoryview(self._maps[newest.index]) as view:
                result = convert(view, newest.bytesused)
        finally:
            v4l2.ioctl(self.fd, v4l2.IOC.QBUF, self._buffer(newest.index))
        return result, int(newest.sequence), skipped

    def stop(self) -> None:
        """Stop streaming, unmap and free the buffers (safe to call twice, and after the
        node went away: a vanished node's errors are ignored, its memory is still unmapped)."""
        v4l2 = self._v4l2
        capture, memory = v4l2.BufferType.VIDEO_CAPTURE, v4l2.Memory.MMAP
        if self.streaming:
            self.streaming = False
            try:
                v4l2.stream_off(self.fd, capture)
            except OSError:
                pass
        maps, self._maps = self._maps, []
        for m in maps:
            m.close()
        if maps:
            try:
                v4l2.free_buffers(self.fd, capture, memory)
            except OSError:
                pass
