"""Frames per second of the ``x11`` capture source: XShm through mss vs the PIL ImageGrab path.

Starts an Xvfb at 1280x720x24 (a free display) and a small X client that moves a coloured
rectangle across the root window at about 60 Hz, so every grab reads a changing screen. Then,
in one run, repeats interleaved:

- **xshm**: `XDisplaySource.next_frame` without pacing (``realtime=False``): the root window's
  size query, ``ShmGetImage`` into mss's shared segment and one BGRX -> RGBA8 pass from the
  segment into the frame; every frame a fresh (720, 1280, 4) RGBA8 array.
- **mss.grab**: the same through mss's public ``grab()`` (which copies the segment into a
  fresh bytearray), then the same BGRX -> RGBA8 pass: what the source does where it cannot
  read the segment itself.
- **imagegrab**: what the source did before, ``np.asarray(ImageGrab.grab(xdisplay=...)
  .convert("RGBA"))`` (PIL's XGetImage through its own X connection, then a conversion).

Also ``ShmGetImage`` alone (mss's grab without the conversion) and a paced run at ``fps = 60``
(frames delivered per second and frames counted as dropped). Medians over repeats; the
machine is shared, so the table reads best as ratios.
Stops everything it started. Writes ``bench/results/x11_capture.json`` and ``.md``.

    .venv/bin/python -m bench.x11_capture [--repeats 7] [--frames 120] [--paced-seconds 3]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import subprocess
import sys
import time

import numpy as np

from bench.common import RESULTS, table, write_result
from device.capture.xdisplay import XDisplaySource, bgrx_to_rgba
from trainer.hosts.webhost.xserver import XServer

WIDTH, HEIGHT = 1280, 720

PAINTER = """
import sys, time
from Xlib import X, display
d = display.Display(sys.argv[1])
root = d.screen().root
gc = root.create_gc(foreground=0xC03020)
bg = root.create_gc(foreground=0x204060)
w, h = int(sys.argv[2]), int(sys.argv[3])
x = 0
while True:
    root.fill_rectangle(bg, 0, 0, w, h)
    root.fill_rectangle(gc, x, h // 4, w // 8, h // 2)
    d.sync()
    x = (x + 16) % (w - w // 8)
    time.sleep(1 / 60)
"""


def rate(fn, frames: int) -> float:
    """Calls of `fn` per second over `frames` calls."""
    t0 = time.perf_counter()
    for _ in range(frames):
        fn()
    return frames / (time.perf_counter() - t0)


def imagegrab_frame(display: str) -> np.ndarray:
    """The previous x11 path: PIL's ImageGrab, converted to RGBA8."""
    from PIL import ImageGrab

    return np.asarray(ImageGrab.grab(xdisplay=display).convert("RGBA"))


def paced(display: str, seconds: float, fps: float = 60.0) -> dict[str, float]:
    """`XDisplaySource` keeping real time at `fps`: frames/s delivered and frames dropped."""
    source = XDisplaySource(display, fps=fps)

    async def run() -> int:
        end = time.monotonic() + seconds
        n = 0
        while time.monotonic() < end:
            await source.next_frame()
            n += 1
        return n

    try:
        t0 = time.monotonic()
        frames = asyncio.run(run())
        elapsed = time.monotonic() - t0
    finally:
        source.close()
    return {"fps_asked": fps, "frames_per_s": frames / elapsed, "frames": frames,
            "dropped": source.stats.dropped}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--frames", type=int, default=120, help="frames per repeat (xshm)")
    ap.add_argument("--paced-seconds", type=float, default=3.0)
    args = ap.parse_args(argv)

    with XServer(f"{WIDTH}x{HEIGHT}x24") as x:
        painter = subprocess.Popen([sys.executable, "-c", PAINTER, x.display, str(WIDTH),
                                    str(HEIGHT)])
        try:
            time.sleep(0.5)
            source = XDisplaySource(x.display, fps=60, realtime=False)
            try:
                screen = source._screen  # the split: grab alone, swizzle alone
                assert screen is not None
                shm = screen.shared_memory
                whole = {"left": 0, "top": 0, "width": WIDTH, "height": HEIGHT}
                frame = asyncio.run(source.next_frame())
                assert frame.pixels.shape == (HEIGHT, WIDTH, 4)

                async def xshm_frames(n: int) -> float:
                    t0 = time.perf_counter()
                    for _ in range(n):
                        await source.next_frame()
                    return n / (time.perf_counter() - t0)

                grabs = max(10, args.frames // 4)
                samples: dict[str, list[float]] = {k: [] for k in (
                    "xshm", "mss_grab", "imagegrab", "mss_grab_no_conversion")}
                imagegrab_frame(x.display)  # warm up both
                asyncio.run(xshm_frames(5))
                for _ in range(args.repeats):
                    samples["xshm"].append(asyncio.run(xshm_frames(args.frames)))
                    samples["imagegrab"].append(rate(lambda: imagegrab_frame(x.display), grabs))
                    samples["mss_grab"].append(rate(
                        lambda: bgrx_to_rgba(screen._sct.grab(whole).raw, WIDTH, HEIGHT),
                        args.frames))
                    samples["mss_grab_no_conversion"].append(rate(
                        lambda: screen._sct.grab(whole), args.frames))
            finally:
                source.close()
            paced_run = paced(x.display, args.paced_seconds)
        finally:
            painter.kill()
            painter.wait(5)

    med = {k: statistics.median(v) for k, v in samples.items()}
    labels = {"xshm": "xshm: x11 source frame (ShmGetImage, one pass to RGBA8)",
              "mss_grab": "mss.grab() copy + the same pass to RGBA8",
              "imagegrab": "imagegrab: PIL ImageGrab + convert RGBA (previous path)",
              "mss_grab_no_conversion": "  ShmGetImage + mss's copy alone, no RGBA8"}
    rows = [[labels[k], med[k], 1e3 / med[k], med[k] / med["imagegrab"]] for k in labels]
    text = (f"x11 capture at {WIDTH}x{HEIGHT}x24 (Xvfb, MIT-SHM {'on' if shm else 'off'}), "
            f"medians of {args.repeats} repeats\n\n"
            + table(["path", "frames/s", "ms/frame", "vs imagegrab"], rows)
            + f"\n\npaced at fps = 60 for {args.paced_seconds:g} s: "
              f"{paced_run['frames_per_s']:.1f} frames/s delivered, "
              f"{paced_run['dropped']} dropped\n")
    print(text)
    (RESULTS / "x11_capture.md").parent.mkdir(parents=True, exist_ok=True)
    (RESULTS / "x11_capture.md").write_text(text)
    path = write_result("x11_capture", {
        "mode": f"{WIDTH}x{HEIGHT}x24", "shared_memory": shm, "repeats": args.repeats,
        "frames_per_repeat": args.frames, "imagegrab_frames_per_repeat": grabs,
        "frames_per_s_median": med, "samples": samples, "paced": paced_run,
        "target_frames_per_s": 60, "target_met": med["xshm"] >= 60})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
