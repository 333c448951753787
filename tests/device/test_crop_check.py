"""The crop check: a moved window is detected by its border and found again; a window whose
content animates is never reported; a window moved out of reach pauses decisions."""

import asyncio
import logging
import time

import numpy as np

from device.actuate import ActionSink
from device.capture import DisplayMode, EmulatedDisplayPort
from device.crop_check import CropCheck
from device.runtime import DeviceRuntime, Fallback
from shaders.preprocess import CropWindow
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights

W, H = 96, 72  # the host window
AT = (40, 30)  # where it is at the start, on a 320x240 desktop


class Game:
    """A window with a frame (title bar, borders) and an interior that animates (seeded)."""

    def __init__(self, animate=True, seed=0):
        self.rng = np.random.default_rng(seed)
        self.animate = animate
        self.t = 0
        frame = np.zeros((H, W, 3), np.uint8)
        frame[:] = (200, 200, 210)
        frame[:10] = (40, 80, 160)  # title bar
        frame[2:8, 4:40:6] = (250, 250, 250)  # "text" in it
        frame[:, :2] = frame[:, -2:] = frame[-2:] = (90, 90, 90)
        self.frame = frame

    def __call__(self):
        window = self.frame.copy()
        if self.animate:
            self.t += 1
            window[14:H - 6, 6:W - 6] = self.rng.integers(0, 256, (H - 20, W - 12, 3))
        return window


class Sink(ActionSink):
    def __init__(self):
        self.sent, self.releases = [], 0

    def send(self, action):
        self.sent.append(action)

    def release_all(self):
        self.releases += 1


class Conn:
    closed = False

    async def request(self, data, timeout):
        class Reply:
            value = 1
        return Reply()

    async def close(self, reason):
        self.closed = True


async def _connect():
    return Conn()


def make(game, every=1, mode=(320, 240)):
    spec = get_preset("miniconv-4")
    encoder = NumpyExecutor(spec, random_weights(spec, np.random.default_rng(0)))
    source = EmulatedDisplayPort(game, DisplayMode(*mode, 60), window_at=AT, realtime=False)
    sink = Sink()
    pushed = []
    push = encoder.push_frame

    def recording_push(pixels, crop):
        pushed.append(pixels[crop.y:crop.y + crop.height, crop.x:crop.x + crop.width].copy())
        return push(pixels, crop)

    encoder.push_frame = recording_push
    rt = DeviceRuntime(source, encoder, sink, _connect, deadline_s=1.0,
                       fallback=Fallback("noop"), crop=CropWindow(*AT, W, H),
                       crop_check=CropCheck(every=every))
    return rt, source, sink, pushed


def steps(rt, n):
    async def main():
        if rt._conn is None:
            await rt.connect_first()
        return [await rt.step() for _ in range(n)]
    return asyncio.run(main())


def test_a_window_moved_by_12_8_is_detected_and_found_again(caplog):
    caplog.set_level(logging.INFO, logger="device.runtime")
    rt, source, sink, pushed = make(Game(animate=False))
    first = steps(rt, 2)
    assert all(r is not None for r in first)
    original_pixels = pushed[0]
    reference = rt.encoder.reset() or rt.encoder.push_frame(source._compose(), rt.crop)
    source.window_at = (AT[0] + 12, AT[1] + 8)
    rt.encoder.reset()
    after = steps(rt, 3)
    assert all(r is not None for r in after)  # found on the frame that detected it
    assert rt.crop == CropWindow(AT[0] + 12, AT[1] + 8, W, H)
    assert rt.stats.crop_moves == 1 and rt.stats.crop_lost == 0
    assert np.array_equal(pushed[-1], original_pixels)  # the same window content...
    features = rt.encoder.push_frame(source._compose(), rt.crop)
    assert np.array_equal(features, reference)  # ...gives the same features
    moved = [r.getMessage() for r in caplog.records if "found again" in r.getMessage()]
    assert len(moved) == 1 and "[40, 30, 96, 72] -> [52, 38, 96, 72]" in moved[0]


def test_an_animated_window_that_stays_is_never_reported(caplog):
    caplog.set_level(logging.INFO, logger="device.runtime")
    rt, _, sink, _ = make(Game(animate=True))
    records = steps(rt, 60)
    assert all(r is not None for r in records)
    assert rt.stats.crop_lost == 0 and rt.stats.crop_moves == 0
    assert rt.crop_check.checks == 59 and rt.crop_check.searches == 0
    assert not [r for r in caplog.records if "crop" in r.getMessage()]
    assert len(sink.sent) == 60


def test_a_window_moved_out_of_reach_pauses_decisions_and_releases_keys(caplog):
    caplog.set_level(logging.INFO, logger="device.runtime")
    rt, source, sink, _ = make(Game(animate=True), every=4)
    steps(rt, 8)
    sent, releases = len(sink.sent), sink.releases
    source.window_at = (AT[0] + 150, AT[1] + 100)  # beyond the ±64 px search
    records = steps(rt, 40)
    lost = [r for r in records if r is None]
    assert len(lost) >= 36  # at most every-1 frames pass before the check sees it
    assert all(r is None for r in records[4:])
    assert len(sink.sent) == sent + len(records) - len(lost)  # nothing sent while lost
    assert sink.releases == releases + 1  # keys released once, at the loss
    assert rt.stats.crop_lost == len(lost) and rt.crop == CropWindow(*AT, W, H)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1  # reported once; the repeats are rate-limited
    msg = warnings[0].getMessage()
    assert "crop [40, 30, 96, 72] no longer holds the task's window" in msg
    assert "border mismatch inner" in msg
    # the window comes back within reach: found, decisions resume
    source.window_at = (AT[0] + 20, AT[1] - 10)
    records = steps(rt, 30)  # a lost crop is searched for every 30th frame
    assert records[-1] is not None and rt.crop == CropWindow(AT[0] + 20, AT[1] - 10, W, H)


def test_the_crop_is_recorded_again_after_a_mode_change():
    rt, source, _, _ = make(Game(animate=False))
    steps(rt, 2)
    source.mode = DisplayMode(400, 300, 60)  # the border around the window differs now
    records = steps(rt, 3)
    assert all(r is not None for r in records) and rt.stats.crop_lost == 0


def test_the_check_is_cheap_at_1080p():
    frame = np.random.default_rng(1).integers(0, 256, (1080, 1920, 3), np.uint8)
    crop = CropWindow(320, 180, 1280, 720)
    check = CropCheck(every=1)
    check.check(frame, crop)  # records
    t0 = time.perf_counter()
    for _ in range(50):
        assert check.check(frame, crop).state == "ok"
    per_check = (time.perf_counter() - t0) / 50
    moved = np.roll(frame, (8, 12), axis=(0, 1))
    t0 = time.perf_counter()
    verdict = check.check(moved, crop)
    per_search = time.perf_counter() - t0
    assert verdict.state == "moved" and verdict.offset == (12, 8)
    print(f"crop check at 1080p: {per_check * 1e3:.3f} ms per check, "
          f"{per_search * 1e3:.1f} ms per search")
    assert per_check < 2e-3 and per_search < 0.5  # generous: 2 shared cores


def test_uyvy_frames_are_checked_on_their_luma():
    class Frame:
        def __init__(self, uyvy):
            self.uyvy = uyvy

    rng = np.random.default_rng(2)
    bus = rng.integers(0, 256, (120, 320), np.uint8)  # 160x120 UYVY
    check = CropCheck(every=1)
    crop = CropWindow(40, 30, 64, 48)
    check.check(Frame(bus), crop)
    assert check.check(Frame(bus.copy()), crop).state == "ok"
    moved = np.roll(bus, (4, 12), axis=(0, 1))  # 6 px right (2 bytes a pixel), 4 down
    verdict = check.check(Frame(moved), crop)
    assert verdict.state == "moved" and verdict.offset == (6, 4)


class Scaled:
    """The game's window drawn `scale` times its size (display scaling), nearest neighbour."""

    def __init__(self, game, scale=1.0):
        self.game, self.scale = game, scale

    def __call__(self):
        window = self.game()
        if self.scale == 1.0:
            return window
        h, w = round(H * self.scale), round(W * self.scale)
        rows = np.minimum((np.arange(h) / self.scale).astype(int), H - 1)
        cols = np.minimum((np.arange(w) / self.scale).astype(int), W - 1)
        return window[np.ix_(rows, cols)]


def test_a_window_drawn_at_another_scale_is_found_with_its_new_size(caplog):
    for scale in (1.1, 0.9):
        caplog.clear()
        caplog.set_level(logging.INFO, logger="device.runtime")
        game = Scaled(Game(animate=True, seed=3))
        rt, source, sink, pushed = make(game)
        assert all(r is not None for r in steps(rt, 2))
        game.scale = scale
        after = steps(rt, 12)
        assert all(r is not None for r in after), scale  # found on the frame that detected it
        want = (*AT, round(W * scale), round(H * scale))
        got = (rt.crop.x, rt.crop.y, rt.crop.width, rt.crop.height)
        # within a pixel: nearest-neighbour scaling draws the 2 px frame 1-3 px wide
        assert max(abs(a - b) for a, b in zip(got, want, strict=True)) <= 1, (scale, got)
        # found once, and the rescaled crop holds from then on (the animated interior too)
        assert rt.stats.crop_moves == 1 and rt.stats.crop_lost == 0, scale
        moved = [r.getMessage() for r in caplog.records if "found again" in r.getMessage()]
        assert len(moved) == 1 and f"-> [{', '.join(map(str, got))}]" in moved[0], moved


def test_a_window_at_a_scale_outside_the_search_stays_lost():
    game = Scaled(Game(animate=False))
    rt, source, sink, pushed = make(game)
    steps(rt, 2)
    game.scale = 1.3
    assert all(r is None for r in steps(rt, 4))
    assert rt.stats.crop_moves == 0 and rt.stats.crop_lost > 0
