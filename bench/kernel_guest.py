"""The device's figures on real kernel drivers: the kernel tests' guest, measured and tabled.

Boots the same QEMU guest as ``tests/kernel`` (Debian's kernel with vivid and dummy_hcd, see
docs/testing.md), runs the same checks, and prints what they measured: frames per second
captured from vivid at 720p60 (RGB24 and UYVY), the time from signal loss to NoSignal and from
signal return to the first frame (medians of 20), the stall and vanish recoveries, HID reports
sent against evdev events seen, the NCM round trip (median of 200), and the whole loop's
decision latency. Under TCG every figure is several times what real hardware gives; they
compare the code's paths with each other on one machine, not with a Pi.

    .venv/bin/python -m bench.kernel_guest

Writes bench/results/kernel_guest.json.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from pathlib import Path

from bench.common import write_result
from tests.kernel.guest import GuestUnavailable, run_in_guest
from tests.kernel.guest_loop import prepare_loop
from tests.kernel.in_guest import CHECKS

ROOT = Path(__file__).resolve().parents[1]


def run_checks() -> dict[str, dict]:
    """Every guest check's results (as tests/kernel/conftest.py runs them)."""
    out = Path(tempfile.mkdtemp(prefix="pf-kernel-bench-"))
    python = ROOT / ".venv" / "bin" / "python"
    prepare_loop(python, out / "loop")
    script = (f"export EGL_PLATFORM=surfaceless PYOPENGL_PLATFORM=egl PF_GUEST_OUT={out} "
              f"PYTHONDONTWRITEBYTECODE=1 PATH=/usr/sbin:/usr/bin:/sbin:/bin\n"
              f"{python} -m tests.kernel.in_guest {out} {' '.join(CHECKS)}\n")
    result = run_in_guest(script, cwd=ROOT, out_dir=out, timeout_s=900)
    found = {name: json.loads((out / f"{name}.json").read_text()) for name in CHECKS
             if (out / f"{name}.json").exists()}
    found["guest"] = {"rc": result.rc, "wall_s": result.wall_s}
    return found


def figures(r: dict[str, dict]) -> dict[str, float | int | str | None]:
    """The table's rows from the checks' results."""
    v, g, loop = r.get("v4l2", {}), r.get("gadget", {}), r.get("loop", {})
    summary = loop.get("summary") or {}

    def median_ms(values: list[float]) -> float | None:
        return statistics.median(values) * 1000 if values else None

    return {
        "vivid 720p60 RGB24 frames/s": v.get("fps_720p60_rgb24"),
        "vivid 720p60 UYVY frames/s": v.get("fps_720p60_uyvy"),
        "signal loss -> NoSignal, median of 20 (ms)":
            median_ms(v.get("signal_loss_to_nosignal_s", [])),
        "signal return -> first frame, median of 20 (ms)":
            median_ms(v.get("signal_return_to_frame_s", [])),
        "stalled stream -> NoSignal (ms)": v.get("stall_to_nosignal_s", 0) * 1000,
        "unplug during a stall -> NoSignal (ms)": v.get("unplug_during_stall_s", 0) * 1000,
        "node unbound -> NoSignal (ms)": v.get("vanish_to_nosignal_s", 0) * 1000,
        "node bound again -> first frame (ms)": v.get("rebind_to_frame_s", 0) * 1000,
        "mode change 720p -> 1080p, first new frame (ms)": v.get("mode_change_s", 0) * 1000,
        "UYVY decoded vs vivid's RGB24, mean |diff|": v.get("uyvy_vs_rgb_mean_abs"),
        "HID key reports sent / evdev key events seen":
            f"{g.get('hid_key_writer_sent')} / {len(g.get('evdev_key_events', []))}",
        "NCM TCP round trip, median of 200 (ms)": g.get("ncm_rtt_ms_median"),
        "loop decisions / actions / timeouts":
            f"{summary.get('decisions')} / {summary.get('actions')} / {summary.get('timeouts')}",
        "loop decision latency p50 / p95 (ms)":
            f"{summary.get('latency_ms_p50', 0):.0f} / {summary.get('latency_ms_p95', 0):.0f}",
        "loop encode median (ms)": summary.get("encode_ms_median"),
        "loop key presses seen on evdev": loop.get("key_presses"),
        "waiting for serve after the other checks (s)": loop.get("serve_wait_s"),
        "guest wall time (s)": r["guest"]["wall_s"],
    }


def main() -> int:
    try:
        results = run_checks()
    except (GuestUnavailable, RuntimeError) as exc:
        print(f"bench.kernel_guest: {exc}", file=sys.stderr)
        return 1
    rows = figures(results)
    width = max(map(len, rows))
    print("device figures on real drivers (QEMU TCG guest, Debian kernel)")
    for name, value in rows.items():
        shown = f"{value:.1f}" if isinstance(value, float) else str(value)
        print(f"  {name:<{width}}  {shown}")
    errors = {name: r["error"] for name, r in results.items() if "error" in r}
    write_result("kernel_guest", {"figures": rows, "errors": errors, "raw": results})
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
