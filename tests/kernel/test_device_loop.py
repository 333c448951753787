"""The whole device loop on real drivers: vivid -> V4L2 source -> GL encoder -> the bridge over
the gadget's NCM link -> `pinfactory serve` -> a keyboard report on /dev/hidg0 -> evdev.

What each test reads was measured in the guest by tests/kernel/guest_loop.py.
"""

from __future__ import annotations

import signal

CHECK = "loop"


def test_serve_answers_over_ncm_and_every_decision_is_an_action_or_a_timeout(check_results):
    r = check_results
    assert r["setup"][0] == 0 and r["serve_ready"]
    assert r["run"][0] == 0, r["run"]
    s = r["summary"]
    assert s["decisions"] == 60
    assert s["actions"] + s["timeouts"] == s["decisions"] and s["actions"] > 0
    assert s["disconnected"] == 0 and s["no_signal"] == 0


def test_the_actions_arrive_as_key_presses_on_the_host_side(check_results):
    r = check_results
    assert r["key_presses"] > 0 and r["key_events"] >= 2 * r["key_presses"] - 1
    assert r["held_after_run"] == []


def test_no_key_stays_held_after_sigterm_or_sigkill(check_results):
    r = check_results
    # `device run` releases, prints its summary and ends by the signal (as systemd expects)
    assert r["sigterm"][0] == -signal.SIGTERM and r["sigterm"][1] >= 5, r["sigterm"]
    assert r["held_after_sigterm"] == []
    assert r["held_at_sigkill"] != []  # killed with a key down: only the release frees it
    assert r["release"][0] == 0, r["release"]
    assert r["held_after_sigkill_release"] == []
