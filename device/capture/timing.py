"""Frame timing for capture sources that pace themselves: a refresh clock, drop counting and
source-change events.

A source that has no hardware frame clock of its own (an X display, for instance) delivers
frames at the refresh times of its mode, as the emulated DisplayPort source does: refresh ``i``
is due ``i`` periods after the clock (re)started; a read before it waits for it, and a read
after later refreshes went by takes the newest one and counts those it skipped as dropped.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

from device.capture.source import DisplayMode

V4L2_EVENT_SOURCE_CHANGE = 5  # the event type, as in linux/videodev2.h
SRC_CH_RESOLUTION = 1 << 0  # V4L2_EVENT_SRC_CH_RESOLUTION, the one change bit V4L2 defines


@dataclass
class CaptureStats:
    """What a capture source counted: frames delivered, dropped (late consumer or link),
    reads without signal, and mode changes."""

    frames: int = 0
    dropped: int = 0
    no_signal: int = 0
    source_changes: int = 0


@dataclass(frozen=True)
class SourceChange:
    """A source-change event with the fields of V4L2's `struct v4l2_event` for
    `V4L2_EVENT_SOURCE_CHANGE`: `sequence` counts the events queued (from 0), `changes` is
    the `u.src_change.changes` bit mask, `timestamp` is monotonic seconds; `mode` is what
    querying the new timings would return."""

    sequence: int
    changes: int
    timestamp: float
    mode: DisplayMode
    type: int = V4L2_EVENT_SOURCE_CHANGE


class RefreshClock:
    """The refresh times of a mode with period `period_s`, from a start that `restart` resets.

    `next_index` is the refresh the next read takes (0 after a restart)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.t0 = time.monotonic()
        self.next_index = 0

    def restart(self, period_s: float | None = None) -> None:
        """Start again at refresh 0 now (a new mode's period, when given)."""
        if period_s is not None:
            self.period_s = period_s
        self.t0 = time.monotonic()
        self.next_index = 0

    def due(self) -> float:
        """The monotonic time the next refresh is due."""
        return self.t0 + self.next_index * self.period_s

    def take(self, now: float | None = None) -> tuple[int, int]:
        """Take a refresh at monotonic time `now`: returns (its index, refreshes skipped).

        A read at or after the next refresh's time that is later than one more period takes
        the newest refresh due and skips the ones before it; `now` None (a source that does not
        keep real time) takes the next refresh and skips none."""
        index, skipped = self.next_index, 0
        if now is not None:
            late = now - self.due()
            if late >= 0:
                skipped = int(late / self.period_s)
                index += skipped
        self.next_index = index + 1
        return index, skipped

    def unread(self, now: float) -> int:
        """Refreshes due by `now` that no read took (counted as dropped on a mode change)."""
        late = now - self.due()
        return int(late / self.period_s) + 1 if late >= 0 else 0


class SourceChanges:
    """Source-change events queued as a V4L2 subscription of depth one queues them: changes
    made before the event is dequeued merge into one event that carries the newest sequence
    number and mode (`device.capture.emulated.SourceChange`); `count` counts every change."""

    def __init__(self) -> None:
        self.count = 0
        self._sequence = 0
        self._event: SourceChange | None = None

    def report(self, mode: DisplayMode) -> SourceChange:
        """Queue a resolution change to `mode`; returns the pending (merged) event."""
        merged = self._event.changes if self._event is not None else 0
        self._event = SourceChange(self._sequence, merged | SRC_CH_RESOLUTION,
                                   time.monotonic(), mode)
        self._sequence += 1
        self.count += 1
        return self._event

    def dequeue(self) -> SourceChange | None:
        """The pending event, once; None when there is none."""
        event, self._event = self._event, None
        return event

    @property
    def pending(self) -> int:
        """Events waiting to be dequeued (0 or 1, as V4L2's `pending`)."""
        return int(self._event is not None)


class ReopenBackoff:
    """The delays between reopen attempts of a capture device after an error: the first is
    `first` seconds, each next one doubles up to `longest`, and a good frame (`reset`) starts
    over from `first`."""

    def __init__(self, first: float, longest: float) -> None:
        if not 0 < first <= longest:
            raise ValueError(f"backoff = {(first, longest)}: expected 0 < first <= longest "
                             "seconds")
        self.first, self.longest = first, longest
        self.wait_s = first  # the delay scheduled last (what the NoSignal message says)
        self.retry_at = 0.0  # monotonic time of the next attempt
        self._next = first

    def schedule(self) -> float:
        """Schedule the next attempt one delay from now; returns that delay."""
        self.wait_s = self._next
        self.retry_at = time.monotonic() + self._next
        self._next = min(self._next * 2, self.longest)
        return self.wait_s

    async def sleep(self) -> None:
        """Wait until the scheduled attempt is due."""
        await asyncio.sleep(max(0.0, self.retry_at - time.monotonic()))

    def reset(self) -> None:
        """A success: the next failure waits `first` again."""
        self._next = self.first
