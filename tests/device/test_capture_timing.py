"""The refresh clock and the source-change queue that self-paced capture sources share."""

from device.capture.source import DisplayMode
from device.capture.timing import SRC_CH_RESOLUTION, RefreshClock, SourceChanges


def test_a_late_read_takes_the_newest_refresh_and_counts_the_skipped_ones():
    clock = RefreshClock(0.1)
    t0 = clock.t0
    assert clock.due() == t0 and clock.take(t0) == (0, 0)
    assert clock.due() == t0 + 0.1
    assert clock.take(t0 + 0.1) == (1, 0)  # on time
    assert clock.take(t0 + 0.55) == (5, 3)  # refreshes 2, 3, 4 went by unread
    assert clock.unread(t0 + 0.55) == 0 and clock.unread(t0 + 0.61) == 1
    assert clock.unread(t0 + 0.86) == 3
    assert clock.take(None) == (6, 0)  # no real time: the next one, nothing skipped
    clock.restart(0.05)
    assert clock.next_index == 0 and clock.period_s == 0.05


def test_changes_before_a_dequeue_merge_into_one_event_with_the_newest_mode():
    changes = SourceChanges()
    assert changes.dequeue() is None and changes.pending == 0
    changes.report(DisplayMode(640, 480, 60))
    changes.report(DisplayMode(800, 600, 60))
    assert changes.pending == 1 and changes.count == 2
    event = changes.dequeue()
    assert (event.sequence, event.changes, event.mode) == (1, SRC_CH_RESOLUTION,
                                                           DisplayMode(800, 600, 60))
    assert changes.dequeue() is None
