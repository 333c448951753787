"""Robustness to capture conditions: pixel students (CartPole, MiniGrid) through the real split loop
under each capture condition alone and a few combined; return as a fraction of the nominal.

Each cell plays pixel CartPole through the whole split policy, as `pinfactory demo` does: a
policy server process (`pinfactory serve`, heads, split mode), an emulated device
(`EmulatedDisplayPort` at 1280x720 with the host window at (64, 48), the GL encoder on this
machine's driver, the bridge over TCP, the USB HID keyboard gadget) and the emulated host,
which sees only HID reports. Between the source and the device runtime every captured frame
goes through one `device.capture.conditions` condition (or a composition), drawn afresh with
the cell's seeded generator at each episode start: the frames the device encodes are what a
real capture chain would deliver (applied to the part of the desktop the device reads, with
margins; see BOX). A frame `FrameDrop` loses is one the host moved on from
without the device seeing it: for a real-time host (CartPole) the device's last key press is
sent again through the gadget (its input stays in effect for that frame) and the next frame
is captured; a turn-based host (`HostKind.turn_based`, MiniGrid) waits for the next key, so a
lost frame changes nothing there, and its device skips repeated frames (`[control]
skip_repeats_ms`, SKIP_REPEATS_S), as docs/capture.md advises for such hosts.

Every cell plays the same host episodes (the host's seed HOST_SEED + seed, far from the seeds
distillation trains and evaluates on), so cells differ only by the condition. The decision
deadline is generous (2 s) so that a loaded machine measures the policy, not its timeouts.

    .venv/bin/python -m bench.robustness                      # distils the demo's student
    .venv/bin/python -m bench.robustness --run demo=RUN_DIR --run aug=RUN2 --episodes 5

``--run LABEL=DIR`` (repeatable) evaluates saved runs (`pinfactory demo --out`, `pinfactory
train --teacher state`) side by side; without one the bench distils the demo's recipe (45,000
frames, 15 rounds, area filter on the crop; cached under the temp dir) and, with
``--augmented``, the same recipe with capture augmentation (`DistillConfig.augment`).
``--minigrid TASK`` plays a MiniGrid pixel student distilled from the grid planner
(`MINIGRID_RECIPES`): its host draws the 84x84 view the student was trained on at 4x in a
framed window (`trainer.hosts.emulation.gym_host.ViewScreen`), the device's crop is the
window and the bundle crops the view inside it (nearest, the same pixels), the actions are its
seven keys (`MINIGRID_KEYS`); an episode counts as played when it succeeds. Each task has its
`HostKind`. Writes bench/results/robustness.json and robustness.png (``--name``).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, machine, table, write_result
from device.capture import conditions as cc
from device.capture.source import CapturedFrame, DisplayMode
from trainer.hosts.emulation.host_kinds import HOST_KINDS, HostKind

RUNS = Path(tempfile.gettempdir()) / "pinfactory-robustness-runs"
# a turn-based host's device skips a repeated frame for up to this long (`[control]
# skip_repeats_ms`, docs/capture.md)
SKIP_REPEATS_S = 0.25
HOST_SEED = 3_000_000  # the host's episodes: unseen by distillation (seed + i, 1_000_000 + ...)
MODE = DisplayMode(1280, 720, 60.0)
WINDOW_AT = (64, 48)  # where the host window (600x400) sits on the desktop, as in the demo
WINDOW = (600, 400)
# The device encodes only the task's band of the window (trainer.library.pixel_envs.TASK_CROPS: rows
# 160..327 of the 600x400 window, so desktop rows 208..375, columns 64..663; checked on the GL
# executor), and its crop check reads the border of its crop, the whole window (desktop
# 64..663 x 48..447), searching +-64 px around it. Conditions are applied to BOX, the part
# of the desktop all of that depends on, with the margins every condition here needs
# (`device.capture.conditions.Within`: the pixels window scale 0.9..1.1 and the offsets
# sample, a corner on JPEG's 16-pixel grid): the device gets exactly the pixels the
# condition on the whole desktop would give, at under half of its cost.
BOX = (0, 0, 768, 512)
ORIGIN = (WINDOW_AT[0] - BOX[0], WINDOW_AT[1] - BOX[1])  # the window's corner, box coordinates
BAND = (ORIGIN[0], ORIGIN[1] + 160, WINDOW[0], 168)  # the band, box coordinates
DEADLINE_S = 2.0
# The window moves (scale, offset) this many frames into the run: the device's crop was set,
# and its crop check (on, as `pinfactory device run` has it) recorded the border, on the
# window where it was configured.
MOVE_AFTER = 30
# Frames the device may pause with its crop lost before the cell ends as "crop lost"
# (detected, not encoded), so that a window never found again stops the cell by itself.
LOST_LIMIT = 600
PLAYS = 475.0
TARGET = 0.95  # every cell at least this fraction of the nominal return (issue 29)

Factory = Callable[[np.random.Generator], cc.Condition]


def _fixed(condition: cc.Condition) -> Factory:
    return lambda rng: condition


def _pointer_over(band: tuple[int, int, int, int]) -> Factory:
    """The pointer resting at a seeded spot over ``band`` (box coordinates; a new spot each
    episode)."""
    def draw(rng: np.random.Generator) -> cc.Condition:
        x, y, w, h = band
        return cc.Pointer(at=(int(x + rng.integers(w)), int(y + rng.integers(h))))
    return draw


def _combined(*parts: Factory, label: str) -> Factory:
    return lambda rng: cc.Compose(tuple(p(rng) for p in parts), label=label)


SCALE_ORIGIN = ORIGIN  # the window grows or shrinks from its top-left corner
RANGE, WB = cc.QuantRange("full_to_limited"), cc.Gain((1.1, 1.0, 0.9))


def _picture() -> list[Factory]:
    """The photometric part of "everything", in a chain's order: gamma +0.3, white balance,
    limited range, 4:2:0, JPEG q75, noise 2."""
    return [_fixed(cc.Gamma(0.3)), _fixed(WB), _fixed(RANGE), _fixed(cc.Chroma420()),
            _fixed(cc.Jpeg(75)), _fixed(cc.SensorNoise(2.0))]


def _stream() -> list[Factory]:
    """The stream part of "everything": 10% repeated and 10% lost frames."""
    return [lambda rng: cc.FrameRepeat(0.1), _fixed(cc.FrameDrop(0.1))]


def cells(band: tuple[int, int, int, int]) -> dict[str, Factory]:
    """Every condition of the table, the pointer drawn over ``band`` (the task's picture)."""
    _pointer = _pointer_over(band)
    return {
        "nominal": _fixed(cc.Identity()),
        "range full->limited": _fixed(RANGE),
        "range limited->full": _fixed(cc.QuantRange("limited_to_full")),
        "gamma +0.3": _fixed(cc.Gamma(0.3)),
        "gamma -0.3": _fixed(cc.Gamma(-0.3)),
        "gain x0.9": _fixed(cc.Gain((0.9, 0.9, 0.9))),
        "gain x1.1": _fixed(cc.Gain((1.1, 1.1, 1.1))),
        "white balance (1.1, 1, 0.9)": _fixed(WB),
        "white balance (0.9, 1, 1.1)": _fixed(cc.Gain((0.9, 1.0, 1.1))),
        "chroma 4:2:2": _fixed(cc.Chroma422()),
        "chroma 4:2:0": _fixed(cc.Chroma420()),
        "window scale x0.9": _fixed(cc.WindowScale(0.9, SCALE_ORIGIN)),
        "window scale x1.1": _fixed(cc.WindowScale(1.1, SCALE_ORIGIN)),
        "window offset (+12, +8)": _fixed(cc.WindowOffset(12, 8)),
        "window offset (-12, -8)": _fixed(cc.WindowOffset(-12, -8)),
        "pointer over the band": _pointer,
        "frame repeats 10%": lambda rng: cc.FrameRepeat(0.1),
        "frame drops 10%": _fixed(cc.FrameDrop(0.1)),
        "JPEG q75": _fixed(cc.Jpeg(75)),
        "sensor noise sigma 3": _fixed(cc.SensorNoise(3.0)),
        # combined, in the order a chain applies them: host window, source colour, link, stream
        "HDMI capture: limited + 4:2:2 + noise 2": _combined(
            _fixed(RANGE), _fixed(cc.Chroma422()), _fixed(cc.SensorNoise(2.0)),
            label="HDMI capture: limited + 4:2:2 + noise 2"),
        "colour: gamma +0.3 + WB + limited": _combined(
            _fixed(cc.Gamma(0.3)), _fixed(WB), _fixed(RANGE),
            label="colour: gamma +0.3 + WB + limited"),
        "stream: pointer + JPEG + repeats + drops": _combined(
            _pointer, _fixed(cc.Jpeg(75)), lambda rng: cc.FrameRepeat(0.1),
            _fixed(cc.FrameDrop(0.1)), label="stream: pointer + JPEG + repeats + drops"),
        "everything": _combined(
            _fixed(cc.WindowScale(1.05, SCALE_ORIGIN)), _fixed(cc.WindowOffset(6, 4)), _pointer,
            *_picture(), *_stream(), label="everything"),
        "everything but the scale": _combined(
            _fixed(cc.WindowOffset(6, 4)), _pointer, *_picture(), *_stream(),
            label="everything but the scale"),
        **{name: _fixed(cc.Identity()) for name in MODE_CHANGES},
    }


# Cells whose host changes its display mode MOVE_AFTER frames into the run (the window stays
# at WINDOW_AT on the larger desktop): the device follows the mode and keeps its crop.
MODE_CHANGES: dict[str, DisplayMode] = {
    "host mode 720p -> 1080p mid-run": DisplayMode(1920, 1080, 60.0)}
CELLS = cells(BAND)  # CartPole's; every task has the same conditions by name


def _box(kind: HostKind) -> tuple[int, int, int, int]:
    """Where the pointer may rest for `kind`, in box coordinates: the task's picture (CartPole's
    band, MiniGrid's view)."""
    if kind.task == "cartpole":
        return BAND
    x, y, w, h = kind.view or (0, 0, *kind.window)
    return (ORIGIN[0] + x, ORIGIN[1] + y, w, h)

DESCRIBE = {
    "window scale x0.9": "nearest neighbour about the window's top-left corner",
    "window offset (+12, +8)": "window moved 12 px right, 8 px down; the crop stays",
    "pointer over the band": "12x19 arrow at a seeded spot over the task's band, per episode",
    "frame repeats 10%": "10% of frames are the previous frame again",
    "frame drops 10%": "10% of frames lost; a real-time host moves on one step with the held key",
    "everything": "scale 1.05, offset (6, 4), pointer, gamma +0.3, WB, limited, 4:2:0, JPEG, "
                  "noise 2, repeats and drops 10%",
    "everything but the scale": "'everything' without its window scale",
}


GEOMETRY = (cc.WindowScale, cc.WindowOffset)


def without_geometry(condition: cc.Condition) -> cc.Condition:
    """`condition` with its window scale and offset left out (the window still where the
    crop was configured)."""
    if isinstance(condition, GEOMETRY):
        return cc.Identity()
    if isinstance(condition, cc.Compose):
        return cc.Compose(tuple(c for c in condition.conditions if not isinstance(c, GEOMETRY)),
                          label=condition.label)
    return condition


class ConditionedSource:
    """A frame source whose frames pass through a capture condition on their way to the
    device; the condition is redrawn (with `rng`) whenever `new_episode()` says so, and a
    frame it drops calls `on_drop` and is replaced by the next capture. For the first
    `move_after` frames of the run the condition's geometry is left out (`without_geometry`).
    The condition applies to `box` of each frame (`device.capture.conditions.Within`)."""

    def __init__(self, source: Any, factory: Factory, rng: np.random.Generator,
                 new_episode: Callable[[], bool], on_drop: Callable[[], None],
                 mode_change: DisplayMode | None = None,
                 box: tuple[int, int, int, int] = BOX, move_after: int = MOVE_AFTER) -> None:
        self.source = source
        self.box = box
        self.move_after = move_after
        self.mode_change = mode_change
        self.factory = factory
        self.rng = rng
        self.new_episode = new_episode
        self.on_drop = on_drop
        self.condition: cc.Condition | None = None
        self.dropped = 0
        self.frames = 0

    @property
    def mode(self) -> DisplayMode:
        return self.source.mode

    def __getattr__(self, name: str) -> Any:  # events, stats, plug state: the source's own
        return getattr(self.source, name)

    async def next_frame(self) -> CapturedFrame:
        if self.condition is None or self.new_episode():
            drawn = self.factory(self.rng)
            self.condition = cc.Within(self.box, drawn)
            self.settling = cc.Within(self.box, without_geometry(drawn))
            self.condition.reset()
            self.settling.reset()
        if self.mode_change is not None and self.frames == self.move_after:
            self.source.set_mode(self.mode_change)
        while True:
            frame = await self.source.next_frame()
            condition = self.settling if self.frames < self.move_after else self.condition
            pixels = condition(frame.pixels, self.rng)
            if pixels is not None:
                self.frames += 1
                return CapturedFrame(pixels, frame.index, frame.t_capture)
            self.dropped += 1
            self.on_drop()

    def close(self) -> None:
        self.source.close()


@dataclass
class Cell:
    """One condition x policy: the episodes' returns and what the loop counted."""

    policy: str
    condition: str
    returns: list[float]
    decisions: int
    timeouts: int
    dropped: int
    seconds: float
    crop_moves: int = 0
    crop_lost_frames: int = 0
    episodes: int = 0  # asked for; fewer returns: the cell ended with the crop lost
    plays: float = PLAYS  # the return an episode needs to count as played (`HostKind.plays`)

    @property
    def paused(self) -> bool:
        """The device found its crop lost and stopped deciding (detected, not encoded)."""
        return len(self.returns) < self.episodes

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")


def play_cell(port: int, key: bytes, bundle: Path, factory: Factory, episodes: int,
              seed: int, mode_change: DisplayMode | None = None,
              kind: HostKind = HOST_KINDS["cartpole"], skip_repeats_s: float = SKIP_REPEATS_S,
              condition_seed: int | None = None) -> tuple[list[float], dict[str, Any], int]:
    """`episodes` host episodes through the split loop under one condition (see the module),
    the host switching to `mode_change` MOVE_AFTER frames in if given; a turn-based host's
    device skips repeated frames for `skip_repeats_s`; the condition's draws are seeded with
    `condition_seed` (default `seed`); (returns, the runtime's stats summary, frames dropped)."""
    from bridge import connect_tcp
    from device.capture import EmulatedDisplayPort
    from device.executors import open_bundle_executor
    from device.hid.descriptors import KEYBOARD
    from device.hid.gadget import HidGadgetWriter, open_node
    from device.run_command import bundle_claim
    from device.runtime import DeviceRuntime, Fallback
    from shaders.bundle import Bundle
    from trainer.hosts.emulation.loop import DEVICE_ID

    with tempfile.TemporaryDirectory() as tmp:
        host = kind.host(Path(tmp) / "hidg0", HOST_SEED + seed)
        raw = EmulatedDisplayPort(host.render, MODE, window_at=WINDOW_AT, realtime=False)
        crop = raw.window_crop(*host.render().shape[:2])
        writer = HidGadgetWriter(KEYBOARD, open_node(host.fifo))
        mapping = kind.mapping()
        last: list[Any] = []

        def sink(action: Any) -> None:
            for report in mapping(action):
                writer.send(report)
            host.pump()  # the host polls its HID endpoint
            last[:] = [action]

        def on_drop() -> None:
            # A real-time host shows a frame the device never sees, with the key still held; a
            # turn-based one waits for the next key, so a missed frame changes nothing.
            if last and not kind.turn_based:
                sink(last[0])

        seen = [0]

        def new_episode() -> bool:
            done = len(host.returns)
            fresh, seen[0] = done != seen[0], done
            return fresh

        rng = np.random.default_rng(seed if condition_seed is None else condition_seed)
        source = ConditionedSource(raw, factory, rng, new_episode,
                                   on_drop, mode_change)
        encoder = open_bundle_executor(bundle, "gl")
        connect = functools.partial(connect_tcp, "127.0.0.1", port, device_id=DEVICE_ID,
                                    key=key, bundle=bundle_claim(Bundle.load(bundle)))
        runtime = DeviceRuntime(source, encoder, sink, connect, deadline_s=DEADLINE_S,
                                fallback=Fallback("hold"), crop=crop, crop_check=True,
                                skip_repeats_s=skip_repeats_s if kind.turn_based else 0.0)

        def finished() -> bool:
            return len(host.returns) >= episodes or runtime.stats.crop_lost > LOST_LIMIT

        async def main() -> None:
            await runtime.connect_first()
            await runtime.run(episodes * (kind.max_steps + 20), until=finished)
            await runtime.close()

        try:
            asyncio.run(main())
        finally:
            encoder.close()
            host.close()
        return list(host.returns[:episodes]), runtime.stats.summary(), source.dropped


# --- the students ---------------------------------------------------------------------------


def cached_run(stem: str, seed: int, augment: str | None = None) -> tuple[Path, bool]:
    """Where a student of `stem` (seed, capture augmentation) is cached under the temp dir,
    and whether a finished run is there already."""
    name = f"{stem}-s{seed}" + (f"-capture-{augment.replace(',', '-')}" if augment else "")
    out = RUNS / name
    return out, (out / "encoder.json").exists() and (out / "train.json").exists()


def distilled_run(seed: int, augment: str | None = None) -> Path:
    """The demo's student (its recipe exactly; with `augment`, capture augmentation in the
    fit), distilled once and cached under the temp dir."""
    from trainer.commands.demo import DEMO_ROUNDS, DEMO_STEPS
    from trainer.lab.distillation.state_distill import DistillConfig, distill
    from trainer.library.training import TrainConfig

    out, done = cached_run("cartpole-demo", seed, augment)
    if done:
        return out
    cfg = TrainConfig(algo="ppo", task="cartpole", encoder="miniconv-4", steps=DEMO_STEPS,
                      seed=seed, out=str(out), n_envs=4, tensorboard=False)
    extra = {"augment": augment} if augment else {}
    dcfg = DistillConfig(rounds=DEMO_ROUNDS, filter="area", crop=True, eval_episodes=3,
                         **extra)
    t0 = time.perf_counter()
    result = distill(cfg, dcfg)
    print(f"distilled {out.name} in {time.perf_counter() - t0:.0f} s: student return "
          f"{result.student_return:.1f} (its last round's evaluation)")
    return out


# the recipes of docs/benchmarks.md's MiniGrid section (`pinfactory train --teacher state`)
MINIGRID_RECIPES = {"minigrid-empty": (6_000, 4), "minigrid-doorkey": (30_000, 8)}


def minigrid_run(task: str, seed: int, augment: str | None = None) -> Path:
    """A MiniGrid pixel student distilled from the grid planner (labelled frames, rounds as
    `MINIGRID_RECIPES`; with `augment`, capture augmentation in the fit and the view's colour
    drawn as a chain would), once, cached under the temp dir."""
    from trainer.lab.distillation.state_distill import DistillConfig, distill
    from trainer.library.training import TrainConfig

    out, done = cached_run(task, seed, augment)
    if done:
        return out
    steps, rounds = MINIGRID_RECIPES[task]
    extra = {"augment": augment} if augment else {}
    cfg = TrainConfig(algo="ppo", task=task, encoder="miniconv-4", steps=steps, seed=seed,
                      out=str(out), n_envs=4, tensorboard=False)
    t0 = time.perf_counter()
    result = distill(cfg, DistillConfig(rounds=rounds, eval_episodes=3, **extra))
    print(f"distilled {out.name} in {time.perf_counter() - t0:.0f} s: student return "
          f"{result.student_return:.3f} (its last round's evaluation)")
    return out


def run_task(run: Path) -> str:
    """The pixel task a saved run trained on (its train.json)."""
    import json

    task = json.loads((run / "train.json").read_text()).get("task", "cartpole")
    if task not in HOST_KINDS:
        raise SystemExit(f"--run {run}: task {task!r} has no emulated host here (known: "
                         f"{', '.join(HOST_KINDS)})")
    return task


def compile_bundle(run: Path, out: Path, kind: HostKind | None = None) -> Path:
    """The run's encoder as a GLSL bundle for llvmpipe, on the preprocess it trained on (or
    the one `kind`'s window needs: the same pixels, found inside the window's frame)."""
    from trainer.library.run_files import run_bundle

    return run_bundle(run, "llvmpipe", kind.preprocess() if kind else None).write(out)


# --- the table ------------------------------------------------------------------------------


def summarise(cells: list[Cell], policies: list[str]) -> list[dict[str, Any]]:
    """One row per condition: each policy's mean return and its fraction of that policy's
    nominal mean, with the share of episodes played (`HostKind.plays`)."""
    nominal = {c.policy: c.mean for c in cells if c.condition == "nominal"}
    rows: dict[str, dict[str, Any]] = {}
    for c in cells:
        row = rows.setdefault(c.condition, {"condition": c.condition})
        row[c.policy] = {
            "mean": c.mean, "median": float(statistics.median(c.returns)) if c.returns else None,
            "min": min(c.returns, default=None),
            "fraction": None if c.paused else c.mean / nominal[c.policy],
            "paused": c.paused, "episodes": c.episodes, "crop_moves": c.crop_moves,
            "crop_lost_frames": c.crop_lost_frames,
            "plays": float(np.mean([r >= c.plays for r in c.returns])) if c.returns else None,
            "returns": c.returns, "decisions": c.decisions, "timeouts": c.timeouts,
            "dropped_frames": c.dropped, "seconds": round(c.seconds, 1)}
    return list(rows.values())


def markdown(rows: list[dict[str, Any]], policies: list[str],
             played: dict[str, str] | None = None) -> str:
    headers = ["condition"]
    for p in policies:
        label = (played or {}).get(p, HOST_KINDS["cartpole"].plays_label)
        headers += [f"{p}: mean return", f"{p}: fraction of nominal", f"{p}: {label}"]
    body = []
    for row in rows:
        line: list[object] = [row["condition"]]
        for p in policies:
            r = row[p]
            if r["paused"]:
                line += [f"crop lost after {len(r['returns'])} of {r['episodes']} episodes",
                         "detected, paused", "-"]
                continue
            mark = "" if r["fraction"] >= TARGET else " **<0.95**"
            moved = f" (crop moved {r['crop_moves']}x)" if r["crop_moves"] else ""
            mean = f"{r['mean']:.1f}" if abs(r["mean"]) >= 10 else f"{r['mean']:.3f}"
            line += [f"{mean}{moved}", f"{r['fraction']:.2f}{mark}", f"{r['plays']:.0%}"]
        body.append(line)
    return table(headers, body)


def plot(rows: list[dict[str, Any]], policies: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 0.32 * len(rows) * max(1, len(policies)) + 1.5))
    y = np.arange(len(rows))
    height = 0.8 / len(policies)
    for i, p in enumerate(policies):
        ax.barh(y + i * height, [r[p]["fraction"] or 0.0 for r in rows], height, label=p)
        for j, r in enumerate(rows):
            if r[p]["paused"]:
                ax.text(0.01, y[j] + i * height, "crop lost: detected, paused", va="center",
                        fontsize=7, color="dimgrey")
    ax.axvline(TARGET, color="grey", lw=0.8, ls="--")
    ax.set_yticks(y + 0.4 - height / 2)
    ax.set_yticklabels([r["condition"] for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.1)
    ax.set_xlabel("return as a fraction of the nominal return (split loop, GL encoder)")
    ax.set_title("Students under capture conditions (split loop)")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


# The parts of "everything but the scale" (without its offset), for `--sweep`: which of them
# together cost the CartPole student its failed episodes. "picture" is its photometric part:
# gamma +0.3, white balance, limited range, 4:2:0, JPEG q75, noise 2; "stream": repeats and
# drops, 10% each.
SWEEPS = {
    "pointer + picture + stream": ("pointer", "picture", "repeats", "drops"),
    "picture + stream": ("picture", "repeats", "drops"),
    "picture + repeats": ("picture", "repeats"),
    "picture + drops": ("picture", "drops"),
    "drops": ("drops",),
}


def sweep_factory(parts: tuple[str, ...], band: tuple[int, int, int, int]) -> Factory:
    """A combination of "everything but the scale"'s parts (SWEEPS), in a chain's order."""
    repeats, drops = _stream()
    pieces = {"pointer": [_pointer_over(band)], "picture": _picture(), "repeats": [repeats],
              "drops": [drops]}
    return _combined(*[f for part in parts for f in pieces[part]], label=" + ".join(parts))


def sweep(port: int, key: bytes, bundle: Path, kind: HostKind, names: list[str],
          draws: int, label: str) -> list[dict[str, Any]]:
    """Each of SWEEPS' `names` on the same host episode (the bench's first) under `draws`
    condition draws (seeds 1000..): which parts of the stack fail it, and how often."""
    out = []
    for name in names:
        factory = sweep_factory(SWEEPS[name], _box(kind))
        returns = []
        for draw in range(draws):
            got, _, _ = play_cell(port, key, bundle, factory, 1, 0, kind=kind,
                                  condition_seed=1000 + draw)
            returns += got
        fails = [r for r in returns if r < kind.plays]
        print(f"{label:>18} | {name:<28} returns {returns}  ({len(fails)} of {draws} below "
              f"{kind.plays:g})", flush=True)
        out.append({"policy": label, "parts": name, "returns": returns,
                    "mean": float(np.mean(returns)), "below_played": len(fails)})
    return out


def parse_runs(items: list[str]) -> dict[str, Path]:
    """``--run LABEL=DIR`` values (a bare DIR is labelled by its name), in order."""
    runs: dict[str, Path] = {}
    for item in items:
        label, _, path = item.rpartition("=")
        runs[label or Path(path).name] = Path(path)
    return runs


def write_outputs(name: str, data: dict[str, Any], rows: list[dict[str, Any]],
                  policies: list[str]) -> None:
    """bench/results/NAME.json (``data``) and NAME.png (the table's fractions)."""
    path = write_result(name, data)
    plot(rows, policies, RESULTS / f"{name}.png")
    print(f"wrote {path} and {name}.png ({machine()['cpu']})")


def main() -> None:
    import torch

    from trainer.hosts.emulation.loop import policy_server, write_keys

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", default=[], metavar="LABEL=DIR",
                   help="a saved CartPole run to evaluate (repeatable); default: distil the "
                        "demo's student")
    p.add_argument("--augmented", metavar="LIST", nargs="?", const="default",
                   help="without --run: also distil the demo recipe with capture augmentation "
                        "(DistillConfig.augment; default list if none given)")
    p.add_argument("--minigrid", action="append", default=[], choices=list(MINIGRID_RECIPES),
                   help="distil a MiniGrid pixel student for this task and play it (its "
                        "84x84 view drawn 4x on the host's screen; repeatable); alone, "
                        "without the CartPole students")
    p.add_argument("--minigrid-augmented", metavar="LIST", nargs="?", const="default",
                   help="with --minigrid: also distil its student with capture augmentation "
                        "(DistillConfig.augment; default list if none given)")
    p.add_argument("--episodes", type=int, default=5, help="host episodes per cell")
    p.add_argument("--seed", type=int, default=0,
                   help="cell seed (conditions' draws) and host seed offset")
    p.add_argument("--cells", nargs="*", choices=list(CELLS), help="only these conditions "
                   "(nominal is always played)")
    p.add_argument("--skip-repeats-ms", type=float, default=SKIP_REPEATS_S * 1e3,
                   help="a turn-based host's device: [control] skip_repeats_ms (default "
                        f"{SKIP_REPEATS_S * 1e3:g}; 0: decide on every frame)")
    p.add_argument("--sweep", nargs="*", choices=list(SWEEPS), metavar="PARTS",
                   help="instead of the table: each combination of \"everything but the "
                        "scale\"'s parts (all if none named) on the first host episode under "
                        "--sweep-draws condition draws")
    p.add_argument("--sweep-draws", type=int, default=10)
    p.add_argument("--name", default="robustness", help="result file name in bench/results")
    p.add_argument("--trust-pickle", action="store_true",
                   help="serve a --run that has only an SB3 model.zip (runs the bench distils "
                        "itself are trusted)")
    args = p.parse_args()
    torch.set_num_threads(1)

    runs = parse_runs(args.run)
    trusted = set(runs) if args.trust_pickle else set()
    if not runs and (args.augmented or not args.minigrid):
        runs["demo student"] = distilled_run(0)
        if args.augmented:
            runs["augmented student"] = distilled_run(0, args.augmented)
        trusted = set(runs)
    for task in args.minigrid:
        label = f"{task} student"
        runs[label] = minigrid_run(task, 0)
        trusted.add(label)
        if args.minigrid_augmented:
            label = f"augmented {task} student"
            runs[label] = minigrid_run(task, 0, args.minigrid_augmented)
            trusted.add(label)
    kinds = {label: HOST_KINDS[run_task(run)] for label, run in runs.items()}
    names = ["nominal", *[c for c in (args.cells or CELLS) if c != "nominal"]]
    work = Path(tempfile.mkdtemp(prefix="bench-robustness-"))
    keys_file, key = write_keys(work)
    played: list[Cell] = []
    t_all = time.perf_counter()
    swept: list[dict[str, Any]] = []
    for i, (label, run) in enumerate(runs.items()):
        bundle = compile_bundle(run, work / f"bundle-{i}", kinds[label])
        # a run with only SB3's model.zip (a pickle) is served only when trusted
        pickle = label in trusted and not (run / "model.safetensors").exists()
        with policy_server(run, "split", keys_file,
                           extra=["--trust-pickle"] if pickle else None) as port:
            kind = kinds[label]
            if args.sweep is not None:
                swept += sweep(port, key, bundle, kind, args.sweep or list(SWEEPS),
                               args.sweep_draws, label)
                continue
            conditions = cells(_box(kind))
            for name in names:
                t0 = time.perf_counter()
                returns, stats, dropped = play_cell(port, key, bundle, conditions[name],
                                                    args.episodes, args.seed,
                                                    MODE_CHANGES.get(name), kind,
                                                    args.skip_repeats_ms / 1e3)
                cell = Cell(label, name, returns, stats["decisions"], stats["timeouts"],
                            dropped, time.perf_counter() - t0, stats["crop_moves"],
                            stats["crop_lost"], args.episodes, kind.plays)
                played.append(cell)
                print(f"{label:>18} | {name:<42} mean {cell.mean:6.3g}  returns "
                      f"{[round(r, 3) for r in returns]}  ({cell.seconds:.0f} s, "
                      f"{cell.timeouts} timeouts, crop moved {cell.crop_moves}x, lost "
                      f"{cell.crop_lost_frames} frames{', paused' if cell.paused else ''})",
                      flush=True)
    if args.sweep is not None:
        write_result(args.name, {"policies": {k: str(v) for k, v in runs.items()},
                                 "host_seed": HOST_SEED, "condition_seeds": [
                                     1000, 999 + args.sweep_draws], "sweeps": swept,
                                 "seconds": round(time.perf_counter() - t_all, 1)})
        print(f"wrote bench/results/{args.name}.json ({machine()['cpu']})")
        return
    policies = list(runs)
    rows = summarise(played, policies)
    md = markdown(rows, policies, {label: kinds[label].plays_label for label in policies})
    print(md)
    data = {"policies": {label: str(run) for label, run in runs.items()},
            "tasks": {label: kinds[label].task for label in policies},
            "episodes_per_cell": args.episodes, "seed": args.seed,
            "host_seed": HOST_SEED + args.seed, "display": str(MODE), "window_at": WINDOW_AT,
            "deadline_s": DEADLINE_S, "skip_repeats_ms": args.skip_repeats_ms,
            "target_fraction": TARGET, "describe": DESCRIBE,
            "seconds": round(time.perf_counter() - t_all, 1), "rows": rows, "markdown": md}
    write_outputs(args.name, data, rows, policies)


if __name__ == "__main__":
    main()
