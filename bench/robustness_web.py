"""Robustness to capture conditions for a pointing student on a real page (MiniWoB++ in Chromium).

The web row of `bench.robustness`: a MiniConv pointing student (`pinfactory webhost train`, the
recipe of docs/benchmarks.md's MiniWoB++ section) plays its task through the device, as
`bench.webhost_device` plays it: the host is `trainer.hosts.webhost.WebHost` (Xvfb + Chromium
+ the emulated HID driver, what `pinfactory webhost run` runs), the head is `pinfactory serve
RUN`, and the device loop runs in this process with the `x11` source on the host's display,
the GL encoder on the bundle `pinfactory export RUN` wrote (its preprocess crops the task area
and area-filters it to 84x84) and the HID sink writing absolute-mouse click reports to the
host's node. Between the source and the device runtime every frame passes through the same
`device.capture.conditions` cells as the CartPole and MiniGrid rows (`bench.robustness.cells`),
applied to a box around the task area, the pointer drawn over the task area.

Each episode: the page seeded as BrowserEnv seeds it (the pointer parked, the frame painted),
then one decision of the device per click until the page's episode is done (at most the
run's own decisions); the page's reward decides. The host's own display does not move, so
the window geometry cells (scale, offset) and the mode change are left out of this row: a
condition that moves the picture without moving the page would have the device click where
the page is not. The device path's own answer to a moved window (the pointer follows its
crop) is tested in tests/device/test_pointer_follows_window.py. A page waits for each click,
so the host is turn-based: a lost frame changes nothing (the device takes the next) and the
device skips repeated frames (`[control] skip_repeats_ms`).

    .venv/bin/python -m bench.robustness_web [--task click-test] [--augmented] [--episodes 50]
    .venv/bin/python -m bench.robustness_web --run LABEL=RUN ... [--cells ...] [--name NAME]

RUN is a student run (`pinfactory webhost train --out RUN`); without one the bench trains the
task's student with the recipe of docs/benchmarks.md and, with ``--augmented``, the same
recipe with ``--augment`` (capture colour in the fit), both cached under the temp dir.
Writes bench/results/robustness_web.json and .png (``--name``).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.robustness import (
    GEOMETRY,
    MODE_CHANGES,
    SKIP_REPEATS_S,
    TARGET,
    Cell,
    ConditionedSource,
    Factory,
    cached_run,
    cells,
    markdown,
    parse_runs,
    summarise,
    write_outputs,
)
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH

CLI = [sys.executable, "-m", "device.command_line"]
SEEDS = 10_000  # the evaluation seeds of the MiniWoB++ section; training used 0..episodes-1
DEADLINE_S = 2.0
MARGIN = 16  # around the task area: the pointer's whole arrow, JPEG's 16-pixel grid
# the recipe of docs/benchmarks.md's MiniWoB++ section, per task: train episodes, extra args
RECIPES = {"click-test": ("400", []), "click-test-2": ("800", []),
           "focus-text": ("400", []), "click-dialog": ("600", [])}


def web_cells() -> list[str]:
    """The cells of `bench.robustness` that leave the picture where the page is."""
    names = []
    for name, factory in cells((0, 0, TASK_WIDTH, TASK_HEIGHT)).items():
        drawn = factory(np.random.default_rng(0))
        parts = getattr(drawn, "conditions", (drawn,))
        if name in MODE_CHANGES or any(isinstance(c, GEOMETRY) for c in parts):
            continue
        names.append(name)
    return names


def trained_run(task: str, seed: int = 0, augment: str | None = None) -> Path:
    """The task's pointing student (`pinfactory webhost train`, RECIPES; with `augment`, its
    ``--augment``), trained once and cached under the temp dir."""
    out, done = cached_run(f"webhost-{task}", seed, augment)
    if done:
        return out
    episodes, extra = RECIPES[task]
    if augment:
        extra = [*extra, "--augment", augment]
    t0 = time.perf_counter()
    subprocess.run([*CLI, "webhost", "train", "--task", task, "--episodes", episodes,
                    "--eval", "0", "--seed", str(seed), "--out", str(out), *extra],
                   check=True, stdout=subprocess.DEVNULL, timeout=3600)
    print(f"trained {out.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def task_box(origin: tuple[int, int], screen: tuple[int, int]) -> tuple[int, int, int, int]:
    """The box the conditions apply to: the task area with MARGIN px around it, its corner on
    the 16-pixel grid (JPEG's MCUs), inside the screen."""
    x0 = max((origin[0] - MARGIN) // 16 * 16, 0)
    y0 = max((origin[1] - MARGIN) // 16 * 16, 0)
    x1 = min(origin[0] + TASK_WIDTH + MARGIN, screen[0])
    y1 = min(origin[1] + TASK_HEIGHT + MARGIN, screen[1])
    return x0, y0, x1 - x0, y1 - y0


def play_web_cell(env: Any, port: int, bundle: Path, node: str, factory: Factory,
                  seeds: range, decisions: int, cell_seed: int) -> tuple[list[float], dict, int]:
    """The seeds' episodes through the device under one condition: (1.0 won / 0.0 lost per
    episode, the runtime's stats summary, frames dropped)."""
    from bridge import connect_tcp
    from device.actuate import HidActionSink
    from device.executors import open_bundle_executor
    from device.hid.descriptors import ABS_MOUSE
    from device.hid.gadget import HidGadgetWriter, open_node
    from device.hid.mapping import AbsolutePointerMapping
    from device.run_command import bundle_claim, open_capture
    from device.runtime import DeviceRuntime, Fallback
    from shaders.bundle import Bundle
    from trainer.hosts.webhost.device_config import wait_click

    box = task_box(env.origin, env.screen)
    fresh = [True]

    def new_episode() -> bool:
        was, fresh[0] = fresh[0], False
        return was

    raw = open_capture("x11", display=env.host.display)
    # no settling frames (move_after 0): the page's picture never moves
    source = ConditionedSource(raw, factory, np.random.default_rng(cell_seed), new_episode,
                               lambda: None, box=box, move_after=0)
    encoder = open_bundle_executor(bundle, "gl")
    sink = HidActionSink(AbsolutePointerMapping(button="click"),
                         HidGadgetWriter(ABS_MOUSE, open_node(node)))
    connect = functools.partial(connect_tcp, "127.0.0.1", port, device_id="robustness-web",
                                key=None, bundle=bundle_claim(Bundle.load(bundle)))
    runtime = DeviceRuntime(source, encoder, sink, connect, deadline_s=DEADLINE_S,
                            fallback=Fallback("hold"), skip_repeats_s=SKIP_REPEATS_S)
    won: list[float] = []

    async def main() -> None:
        await runtime.connect_first()
        for seed in seeds:
            env.reset(seed=seed)
            encoder.reset()
            fresh[0] = True
            state: dict[str, Any] = {}
            for _ in range(decisions):
                ups = env.host.page.state().get("ups", 0)
                while await runtime.step() is None:  # a skipped repeat or a lost frame
                    pass
                # in a thread: the click's release is held on this loop (the tap), and the
                # page sees its mouse-up only once the loop sends it
                state = await asyncio.to_thread(wait_click, env, ups)
                if state.get("done"):
                    break
            won.append(float(bool(state.get("done") and (state.get("reward") or 0) > 0)))
        await runtime.close()

    try:
        asyncio.run(main())
    finally:
        encoder.close()
        raw.close()
    return won, runtime.stats.summary(), source.dropped


def main(argv: list[str] | None = None) -> None:
    from trainer.hosts.webhost.browser_env import BrowserEnv
    from trainer.hosts.webhost.web_host import WebHost
    from trainer.library.serve.launcher import ServerProcess, serve_command

    names = web_cells()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", default=[], metavar="LABEL=DIR",
                   help="a student run (pinfactory webhost train --out RUN) to play "
                        "(repeatable); default: train the task's recipe")
    p.add_argument("--augmented", metavar="LIST", nargs="?", const="default",
                   help="without --run: also train the recipe with `--augment LIST` "
                        "(default list if none given) and play both")
    p.add_argument("--task", default="click-test", choices=list(RECIPES))
    p.add_argument("--episodes", type=int, default=50, help="episodes (seeds) per cell")
    p.add_argument("--seed", type=int, default=0, help="the cells' condition draws")
    p.add_argument("--cells", nargs="*", choices=names, help="only these (nominal always)")
    p.add_argument("--name", default="robustness_web", help="result file name in bench/results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    runs = parse_runs(args.run)
    if not runs:
        runs[f"{args.task} student"] = trained_run(args.task)
        if args.augmented:
            runs[f"augmented {args.task} student"] = trained_run(args.task, 0, args.augmented)
    chosen = ["nominal", *[c for c in (args.cells or names) if c != "nominal"]]
    seeds = range(SEEDS, SEEDS + args.episodes)
    played: list[Cell] = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="robustness-web-") as work, \
            WebHost(args.task) as host:
        env = BrowserEnv(args.task, host=host, filter="area", action="absolute")
        try:
            node = host.ready()["hid"]["abs-mouse"]
            ox, oy = env.origin
            box = task_box(env.origin, env.screen)
            conditions = cells((ox - box[0], oy - box[1], TASK_WIDTH, TASK_HEIGHT))
            for i, (label, run) in enumerate(runs.items()):
                saved = json.loads((run / "train.json").read_text())
                if [*env.origin] != saved.get("origin") or [*env.screen] != saved.get("screen"):
                    raise SystemExit(f"run {run}: made for origin {saved.get('origin')} on "
                                     f"{saved.get('screen')}, the host has {env.origin} on "
                                     f"{env.screen}")
                decisions = int(saved.get("decisions", 1))
                env.max_steps = decisions
                bundle = Path(work) / f"bundle-{i}"
                subprocess.run([*CLI, "export", str(run), "--profile", "llvmpipe", "--out",
                                str(bundle)], check=True, timeout=120, capture_output=True)
                with ServerProcess(serve_command("heads", run, "--port", "0"),
                                   timeout_s=120) as server:
                    for name in chosen:
                        t0 = time.perf_counter()
                        won, stats, dropped = play_web_cell(
                            env, server.port, bundle, node, conditions[name], seeds,
                            decisions, args.seed)
                        cell = Cell(label, name, won, stats["decisions"], stats["timeouts"],
                                    dropped, time.perf_counter() - t0, episodes=args.episodes,
                                    plays=0.5)
                        played.append(cell)
                        print(f"{label:>26} | {name:<42} success {cell.mean:.2f} "
                              f"({cell.seconds:.0f} s, {cell.decisions} decisions, "
                              f"{cell.timeouts} timeouts, {dropped} frames dropped)", flush=True)
        finally:
            env.close()
    policies = list(runs)
    rows = summarise(played, policies)
    md = markdown(rows, policies, {label: "episodes won" for label in policies})
    print(md)
    data = {"policies": {label: str(run) for label, run in runs.items()}, "task": args.task,
            "episodes_per_cell": args.episodes, "seeds": [seeds[0], seeds[-1]],
            "cell_seed": args.seed, "deadline_s": DEADLINE_S,
            "skip_repeats_ms": SKIP_REPEATS_S * 1e3, "target_fraction": TARGET,
            "seconds": round(time.perf_counter() - t_all, 1), "rows": rows, "markdown": md}
    write_outputs(args.name, data, rows, policies)


if __name__ == "__main__":
    main()
