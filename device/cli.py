"""`pinfactory device …`: the edge-device commands (no torch needed).

    pinfactory device encode BUNDLE IMAGE... [--out DIR] [--executor gl|numpy]
    pinfactory device bench BUNDLE [--frames N] [--frame-size H W]
    pinfactory device run --config device.toml [--decisions N]
    pinfactory device init-config [--out device.toml] [--bundle DIR] [--images PNG...] ...
    pinfactory device screenshot --source emulated|files|x11|v4l2 ... [--out screenshot.png]

No command replaces a file that exists unless given ``--force``.

``device run`` exits 0 when the run ends as asked; 2 with one line on a settings mistake or a
refusal no retry mends (a wrong key or unknown device id, a bundle the server does not serve, an
NKey the hub refuses), at once and without retrying; 3 when a bounded run (``--decisions N``)
ends without a single ACTION from the server (the line says why). An unreachable server is
retried, on the fallback, for as long as the run goes on.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from device.options import (
    host_port,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    refuse_overwrite,
)

CAPTURE_CHOICES = ("emulated", "files", "x11", "v4l2")
RUN_EXIT_STATUS = """\
exit status: 0 the run ended as asked; 2 one line: a settings mistake, or a refusal no retry
mends (wrong key or unknown device id, a bundle not exported from the served run, an NKey the
hub refuses), at once, no retries; 3 a bounded run (--decisions N) ended without one ACTION
from the server (the line says why). An unreachable server is retried while the run goes on."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="device_command", required=True)
    enc = sub.add_parser("encode", help="encode images into uint8 feature maps (.npy)")
    enc.add_argument("bundle", help="bundle directory written by `pinfactory export`")
    enc.add_argument("images", nargs="+", help="image files, encoded as consecutive frames")
    enc.add_argument("--out", default=".", help="directory for the .npy feature maps")
    enc.add_argument("--executor", default="gl", choices=("gl", "numpy"),
                     help="gl (default) or the numpy CPU fallback")
    enc.add_argument("--independent", action="store_true",
                     help="start a new frame stack for every image")
    enc.add_argument("--crop", type=int, nargs=4, metavar=("X", "Y", "W", "H"),
                     help="crop window of each image, in pixels")
    bench = sub.add_parser("bench", help="frames/s, and the time of each stage (upload, "
                           "preprocess, passes, readback) waited for alone")
    bench.add_argument("bundle", help="bundle directory")
    bench.add_argument("--frames", type=positive_int, default=200, help="timed frames")
    bench.add_argument("--frame-size", type=int, nargs=2, metavar=("H", "W"),
                       help="captured frame size (default: the encoder input size)")
    bench.add_argument("--executor", default="gl", choices=("gl", "numpy"))
    bench.add_argument("--json", help="also write the figures to this JSON file")

    run = sub.add_parser("run", help="the edge runtime: capture, encode, ask, actuate",
                         epilog=RUN_EXIT_STATUS)
    run.add_argument("--config", required=True,
                     help="device TOML (`pinfactory device init-config` writes one)")
    run.add_argument("--decisions", type=non_negative_int,
                     help="stop after N decisions (default: the config's [control] decisions)")
    run.add_argument("--metrics", metavar="FILE",
                     help="append a live JSON-lines record every --metrics-interval seconds "
                          "(decisions/s, latency, connection, sink counters; docs/host.md)")
    run.add_argument("--metrics-interval", type=positive_float, default=0.5, metavar="S",
                     help="seconds between --metrics records")
    run.add_argument("--thumbnail-every", type=non_negative_float, default=0.0, metavar="S",
                     help="with --metrics FILE: every S seconds replace FILE's .frame.png with "
                          "the latest captured frame, 160 px wide, its crop outlined, for the "
                          "host console (default 0: off)")
    run.add_argument("--insecure-permissions", action="store_true",
                     help="use a key_file or hub_seed_file that others may read (refused "
                          "otherwise, like ssh; better: chmod 600 it)")

    init = sub.add_parser("init-config", help="write a commented run-loop device.toml")
    init.add_argument("--out", default="device.toml", help="file to write")
    init.add_argument("--force", action="store_true", help="replace the file if it exists")
    init.add_argument("--server", type=host_port, metavar="HOST:PORT",
                      help="the policy server (default: [server] host and port's defaults)")
    init.add_argument("--device-id", default="pi-01", help="this device's id in the key store")
    init.add_argument("--key-file", default="/etc/pinfactory/device.key",
                      help="the device's hex key file (`pinfactory keys new` writes one)")
    init.add_argument("--bundle", help="encoder bundle directory (`pinfactory export` writes "
                                       "one; default: [encoder] bundle's default)")
    init.add_argument("--executor", choices=("gl", "numpy"),
                      help="encoder executor (default: [encoder] executor's default)")
    init.add_argument("--images", nargs="+", metavar="IMAGE",
                      help="capture from these image files (default: [capture] type's "
                           "default)")
    init.add_argument("--actuator", choices=("hid", "log"),
                      help="hid: the USB gadget; log: print the actions (default: [actuator] "
                           "type's default)")
    init.add_argument("--decisions", type=non_negative_int, default=0,
                      help="stop after N decisions (0: run forever)")

    shot = sub.add_parser("screenshot", help="capture one frame from a capture source")
    shot.add_argument("--source", required=True, choices=CAPTURE_CHOICES,
                      help="emulated: a test pattern; files: image files; x11: an X display; "
                           "v4l2: a capture device")
    shot.add_argument("--out", default="screenshot.png", help="image to write (PNG by suffix)")
    shot.add_argument("--force", action="store_true", help="replace the file if it exists")
    shot.add_argument("--mode", help="WIDTHxHEIGHT[@HZ]: the emulated display (default "
                                     "640x480@60) or the mode to ask a V4L2 device for")
    shot.add_argument("--images", nargs="+", metavar="IMAGE", help="files source: the images")
    shot.add_argument("--display", default=":0", help="x11 source: the display")
    shot.add_argument("--device", default="/dev/video0", help="v4l2 source: the device node")


def run(args: argparse.Namespace) -> int:
    if args.device_command == "encode":
        return _encode(args)
    if args.device_command == "run":
        from device.run_command import run_device

        if args.thumbnail_every and not args.metrics:
            raise ValueError(f"--thumbnail-every {args.thumbnail_every:g}: needs --metrics FILE "
                             "(the thumbnail goes beside it)")
        return run_device(args.config, args.decisions, args.metrics, args.metrics_interval,
                          insecure_permissions=args.insecure_permissions,
                          thumbnail_every_s=args.thumbnail_every)
    if args.device_command == "init-config":
        return _init_config(args)
    if args.device_command == "screenshot":
        return _screenshot(args)
    return _bench(args)


def _init_config(args: argparse.Namespace) -> int:
    from device.config import load_device_config
    from device.run_command import device_toml

    settings: dict[str, dict[str, object]] = {
        "server": {"device_id": args.device_id, "key_file": args.key_file},
        "encoder": {}, "capture": {}, "control": {"decisions": args.decisions},
        "actuator": {}}
    if args.server:
        settings["server"].update(host=args.server[0], port=args.server[1])
    for table, key, given in (("encoder", "bundle", args.bundle),
                              ("encoder", "executor", args.executor),
                              ("capture", "paths", args.images),
                              ("actuator", "type", args.actuator)):
        if given is not None:
            settings[table][key] = given
    refuse_overwrite(args.out, args.force)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(device_toml(settings))
    cfg = load_device_config(out)
    print(f"wrote {out}: server {cfg.server.host}:{cfg.server.port}, device "
          f"{cfg.server.device_id!r}, bundle {cfg.encoder.bundle}, capture {cfg.capture.type}, "
          f"actuator {cfg.actuator.type}")
    return 0


def _screenshot(args: argparse.Namespace) -> int:
    from device.run_command import capture_screenshot, open_capture

    refuse_overwrite(args.out, args.force)
    source = open_capture(args.source, images=args.images, display=args.display,
                          capture_device=args.device, mode=args.mode)
    width, height = capture_screenshot(source, args.out)
    print(f"wrote {args.out}: one {width}x{height} frame from the {args.source} source")
    return 0


def _load_image(path: str):
    import numpy as np
    from PIL import Image

    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGBA"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: image not found") from None
    except OSError as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None


def _encode(args: argparse.Namespace) -> int:
    import numpy as np

    from device.executors import open_bundle_executor
    from shaders.preprocess import CropWindow

    executor = open_bundle_executor(args.bundle, args.executor)
    crop = CropWindow(*args.crop) if args.crop else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        for path in args.images:
            if args.independent:
                executor.reset()
            features = executor.push_frame(_load_image(path), crop)
            target = out / f"{Path(path).stem}.npy"
            np.save(target, features, allow_pickle=False)
            print(f"{path} -> {target} {features.shape[0]}x{features.shape[1]}x"
                  f"{features.shape[2]} uint8 ({features.nbytes} bytes)")
    finally:
        executor.close()
    return 0


def bench_executor(executor, frames: int, frame_size: tuple[int, int]) -> dict:
    """Time `frames` captured frames through `executor`; medians in milliseconds."""
    import numpy as np

    rng = np.random.default_rng(0)
    pool = [rng.integers(0, 256, (*frame_size, 4), np.uint8) for _ in range(8)]
    for f in pool[:5]:
        executor.push_frame(f)
    totals = []
    for i in range(frames):
        t0 = time.perf_counter()
        executor.push_frame(pool[i % len(pool)])
        totals.append(time.perf_counter() - t0)
    result = {"executor": executor.name, "frames": frames, "frame_size": list(frame_size),
              "frame_ms_median": statistics.median(totals) * 1e3,
              "fps_median": 1.0 / statistics.median(totals)}
    if executor.name == "gl":
        # Each stage of a frame timed to completion (glFinish), so one stage's GPU work is
        # not counted in the next. A frame above runs the same stages pipelined, without the
        # waits: the stages' sum (stages_ms_median) may exceed frame_ms_median.
        gl = executor.gl
        upload, prep, per_pass, readback, sums = [], [], [], [], []
        for i in range(min(frames, 50)):
            t0 = time.perf_counter()
            executor.upload_frame(pool[i % len(pool)])
            gl.glFinish()
            t1 = time.perf_counter()
            executor.preprocess(None)
            gl.glFinish()
            t2 = time.perf_counter()
            timings: list[float] = []
            executor.run_layers(timings)
            t3 = time.perf_counter()
            executor.read_features()
            t4 = time.perf_counter()
            upload.append(t1 - t0)
            prep.append(t2 - t1)
            per_pass.append(timings)
            readback.append(t4 - t3)
            sums.append(t4 - t0)
        columns = zip(*per_pass, strict=True)
        result["upload_ms_median"] = statistics.median(upload) * 1e3
        result["preprocess_ms_median"] = statistics.median(prep) * 1e3
        result["pass_ms_median"] = {n: statistics.median(col) * 1e3
                                    for n, col in zip(executor.layer_pass_names, columns,
                                                      strict=True)}
        result["readback_ms_median"] = statistics.median(readback) * 1e3
        result["stages_frames"] = len(sums)
        result["stages_ms_median"] = statistics.median(sums) * 1e3
        result["renderer"] = executor.context.describe()
    return result


def _bench(args: argparse.Namespace) -> int:
    from device.executors import open_bundle_executor

    executor = open_bundle_executor(args.bundle, args.executor)
    size = tuple(args.frame_size) if args.frame_size else (executor.spec.height,
                                                           executor.spec.width)
    try:
        result = bench_executor(executor, args.frames, size)
    finally:
        executor.close()
    print(f"{result['executor']} executor, {size[1]}x{size[0]} frames: "
          f"{result['fps_median']:.1f} frames/s (median {result['frame_ms_median']:.3f} ms a "
          "frame, its stages pipelined)")
    if "pass_ms_median" in result:
        print(f"  each stage waited for (glFinish), medians of {result['stages_frames']} "
              "frames:")
        stages = {"upload": result["upload_ms_median"],
                  "preprocess": result["preprocess_ms_median"], **result["pass_ms_median"],
                  "readback": result["readback_ms_median"]}
        for name, ms in stages.items():
            print(f"  {name:<22}{ms:8.3f} ms")
        print(f"  {'stages one by one':<22}{result['stages_ms_median']:8.3f} ms (the waits "
              "add to a pipelined frame's time)")
        print(f"  renderer: {result['renderer']}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    sys.stdout.flush()
    return 0
