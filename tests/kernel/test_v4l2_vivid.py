"""The V4L2 source against a real V4L2 driver: vivid's HDMI input in the test guest.

What each test reads was measured in the guest by tests/kernel/guest_v4l2.py.
"""

from __future__ import annotations

CHECK = "v4l2"


def test_the_edid_is_loaded_once_per_boot_and_the_host_mode_is_captured(check_results):
    r = check_results
    assert r["edid_held"] and r["edid_loads_first_open"] == 1
    assert r["edid_loads_second_source"] == 0  # a restarted runtime pulses no hot-plug
    assert r["mode"] == [1280, 720, 60.0]  # vivid's default timings, the rate from them
    assert r["frame_shape"] == [720, 1280, 3] and r["frame_mean"] > 0
    assert r["fps_720p60_rgb24"] > 1
    # after a 0.5 s pause every filled buffer but the newest is skipped (4 buffers: 3)
    assert r["skipped_after_pause"] >= 2


def test_twenty_signal_losses_and_returns_recover_without_a_hang(check_results):
    lost = check_results["signal_loss_to_nosignal_s"]
    back = check_results["signal_return_to_frame_s"]
    assert len(lost) == len(back) == 20
    # the source-change event ends the stream at once; the first reopen after the return
    # is at most the backoff's longest delay (0.5 s here) away
    assert max(lost) < 3.0 and max(back) < 5.0


def test_a_stalled_stream_gives_nosignal_within_the_stall_time_and_an_unplug_wakes_it(
        check_results):
    r = check_results
    assert 0.9 <= r["stall_to_nosignal_s"] < 3.0 and r["stalls"] >= 1
    assert "no signal" in r["unplug_during_stall"]
    assert r["unplug_during_stall_s"] < 1.0  # the event, not the stall timeout


def test_a_mode_change_reallocates_at_the_new_size(check_results):
    r = check_results
    assert r["mode_change_target"] == "1920x1080p60"
    assert r["mode_change_shape"] == [1080, 1920, 3]
    assert r["mode_change_mode"] == [1920, 1080, 60.0] and r["mode_change_events"] >= 1


def test_a_vanished_node_is_reopened_when_it_returns(check_results):
    r = check_results
    assert r["node_gone"] and r["vanish_errors"] == 1 and r["vanish_to_nosignal_s"] < 3.0
    assert r["rebind_frame_shape"] == [720, 1280, 3] and r["rebind_to_frame_s"] < 10


def test_uyvy_is_captured_unconverted_and_decodes_to_vivids_own_rgb(check_results):
    r = check_results
    assert r["uyvy_frame"] == ["UYVYFrame", [720, 2560]]
    assert r["fps_720p60_uyvy"] > 1
    # decoded as the format says, within chroma subsampling's error of vivid's RGB24 picture;
    # decoded as something else, visibly off
    assert r["uyvy_vs_rgb_mean_abs"] < 3.0
    assert r["uyvy_wrong_encoding_mean_abs"] > 2 * r["uyvy_vs_rgb_mean_abs"] + 1
