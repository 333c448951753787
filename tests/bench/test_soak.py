"""The pure parts of `bench.soak`: reading /proc, the growth fit after warm-up, the flatness
of counts, and the fault accounting. (The soak itself is a benchmark: `python -m bench.soak`.)
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bench.soak import (
    ProcSample,
    Sampler,
    after_warmup,
    fault_identity,
    fit_line,
    gl_object_figures,
    gl_objects_line,
    growth,
    parse_io,
    parse_status,
    per_thousand,
    process_figures,
    read_process,
    spread,
    verdicts,
)

STATUS = """Name:\tpython
Umask:\t0022
State:\tS (sleeping)
VmPeak:\t  400000 kB
VmRSS:\t  151168 kB
RssAnon:\t   90000 kB
Threads:\t7
SigQ:\t0/95000
"""

IO = """rchar: 6976
wchar: 12
syscr: 10
syscw: 1
read_bytes: 0
write_bytes: 8192
cancelled_write_bytes: 4096
"""


def test_status_gives_rss_in_kb_and_threads():
    assert parse_status(STATUS) == {"rss_kb": 151168, "threads": 7}


def test_a_zombie_status_has_no_rss():
    zombie = "\n".join(line for line in STATUS.splitlines() if not line.startswith("VmRSS"))
    with pytest.raises(ValueError, match="VmRSS"):
        parse_status(zombie)


def test_io_counters():
    io = parse_io(IO)
    assert io["write_bytes"] == 8192 and io["cancelled_write_bytes"] == 4096 and io["wchar"] == 12


def test_read_process_from_a_proc_tree(tmp_path):
    base = tmp_path / "4242"
    (base / "fd").mkdir(parents=True)
    for fd in ("0", "1", "2", "5"):
        (base / "fd" / fd).touch()
    (base / "status").write_text(STATUS)
    (base / "io").write_text(IO)
    assert read_process(4242, tmp_path) == ProcSample(151168, 7, 4, 8192)


def test_read_process_of_this_process_and_of_one_gone():
    me = read_process(os.getpid())
    assert me.rss_kb > 1000 and me.threads >= 1 and me.fds >= 3
    assert me.write_bytes is not None
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()  # reaped: its /proc entry is gone
    sampler = Sampler({"me": os.getpid(), "gone": child.pid})
    row = sampler.sample(10, note="x")
    assert row["x"] == 10 and row["note"] == "x" and row["gone"] is None
    assert row["me"]["rss_kb"] > 1000
    assert [x for x, _ in sampler.series("me")] == [10] and sampler.series("gone") == []


def test_fit_line_recovers_a_line():
    xs = [0, 10, 20, 30, 40]
    slope, intercept = fit_line(xs, [3 + 0.5 * x for x in xs])
    assert slope == pytest.approx(0.5) and intercept == pytest.approx(3)
    with pytest.raises(ValueError):
        fit_line([5, 5], [1, 2])
    with pytest.raises(ValueError):
        fit_line([1, 2], [1])


def test_growth_is_fitted_after_the_first_tenth():
    # a warm-up climb of 5,000 kB in the first 10% of the decisions, then 2 kB per 10^5
    xs = list(range(0, 1_000_001, 10_000))
    ys = [100_000 + min(x, 100_000) // 20 + max(0, x - 100_000) * 2 // 100_000 for x in xs]
    g = growth(xs, ys, per=1e6)
    assert g["slope_per"] == pytest.approx(20, abs=0.5)  # kB per 10^6 decisions
    assert g["first"] == 100_000 and g["last"] == ys[-1]
    assert g["warmup_x"] == 100_000 and g["first_after_warmup"] == 105_000
    assert g["samples"] == 101 and g["samples_fitted"] == 91
    assert g["max_first_half"] < g["max_second_half"] == ys[-1]
    assert growth(xs, ys, per=1e6, fraction=0.0)["slope_per"] > 1000  # the climb, unfitted


def test_a_sawtooth_fits_a_noisy_line_but_its_peaks_stay_level():
    xs = list(range(100))
    ys = [1000 + 900 * ((x // 10) % 2) for x in xs]  # memory given back and taken again
    g = growth(xs, ys, per=1e3)
    assert g["max_first_half"] == g["max_second_half"] == 1900


def test_growth_without_enough_samples_has_no_slope():
    assert growth([5], [100], per=1e6)["slope_per"] is None
    assert after_warmup([]) == 0


def test_spread_calls_a_jittering_count_flat_and_a_climbing_one_not():
    assert spread([7, 8, 7, 8, 8, 7, 8, 7]) == {"min": 7, "max": 8, "flat": True}
    assert spread([9, 9, 9, 10, 11, 12])["flat"] is False
    assert spread([4])["flat"] is True
    assert spread([])["flat"] is None


def test_bytes_per_thousand():
    assert per_thousand(4096, 8192, 1_000, 5_000) == pytest.approx(1024)
    assert per_thousand(0, 10, 5, 5) is None


def test_process_figures_and_verdicts():
    series = [(x, ProcSample(50_000 + (x >= 100) * 300, 7, 9 + (x % 200 == 0),
                             4096 + 4096 * (x >= 600)))
              for x in range(0, 1001, 50)]
    f = process_figures(series, per=1e6)
    assert f["rss_kb"]["slope_per"] == pytest.approx(0, abs=1e-6)
    assert f["fds"]["min"] == 9 and f["fds"]["max"] == 10 and f["fds"]["after_warmup"]["flat"]
    assert f["threads"]["after_warmup"] == {"min": 7, "max": 7, "flat": True}
    assert f["write_bytes"]["total"] == 4096
    assert f["write_bytes"]["per_1k_after_warmup"] == pytest.approx(4096 / 900 * 1000)
    assert verdicts(f) == {"rss": True, "fds_flat": True, "threads_flat": True, "disk": False}
    assert verdicts(f, disk_target=None)["disk"] is None
    assert process_figures([], per=1e6) == {"samples": 0}


def _fault_result(**changes):
    summary = {"decisions": 100, "actions": 80, "timeouts": 1, "disconnected": 18,
               "interrupted": 1, "reconnects": 3, "no_signal": 40, "sink": {"SENT": 105}}
    result = {"restarts": 3, "unplugs": 3, "answered": 82, "host_reports": 105,
              "held_at_end": (frozenset(), 0, 0), "violations": [], "summary": summary}
    for key, value in changes.items():
        (summary if key in summary else result)[key] = value
    return result


def test_gl_objects_flat_and_a_leak():
    flat = [{"x": i * 100, "gl_objects": {"textures": 7, "buffers": 1}} for i in range(20)]
    figures = gl_object_figures(flat)
    assert figures["flat"] and figures["textures"]["min"] == figures["textures"]["max"] == 7
    assert gl_objects_line(figures) == ("GL objects (asked of the driver): buffers 1, "
                                        "textures 7; flat.")
    leaking = [{"x": i * 100, "gl_objects": {"textures": 7 + i // 5, "buffers": 1}}
               for i in range(20)]
    figures = gl_object_figures(leaking)
    assert not figures["flat"] and not figures["textures"]["after_warmup"]["flat"]
    assert gl_objects_line(figures).endswith("textures 7-10; NOT flat.")
    assert gl_object_figures([{"x": 1}, {"x": 2, "gl_objects": None}]) is None
    assert gl_objects_line(None) == "GL objects: not in the device's records."


def test_fault_identity_holds_for_a_consistent_run():
    assert fault_identity(_fault_result()) == []


@pytest.mark.parametrize("changes, says", [
    ({"disconnected": 17}, "decisions 100 != "),
    ({"answered": 79}, "answered 79 outside"),
    ({"answered": 86}, "answered 86 outside"),  # more than one in flight per restart
    ({"host_reports": 104}, "host received 104"),
    ({"sink": {"SENT": 105, "DROPPED": 1}}, "host received 105"),
    ({"reconnects": 2}, "2 reconnects for 3 restarts"),
    ({"no_signal": 2}, "no_signal 2 for 3 unplugs"),
    ({"held_at_end": (frozenset({4}), 0, 0)}, "held at the end"),
    ({"violations": ["unplug 1: 2 decisions without a signal"]}, "without a signal"),
])
def test_fault_identity_names_what_is_wrong(changes, says):
    wrong = fault_identity(_fault_result(**changes))
    assert len(wrong) == 1 and says in wrong[0], wrong
