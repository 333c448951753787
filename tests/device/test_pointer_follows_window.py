"""An absolute pointer policy aims at its window: when the device finds the window moved or
resized (its crop check), or the host's screen changes mode, the clicks follow the window
instead of landing where it used to be."""

import asyncio

import numpy as np
import pytest

from device.actuate import HidActionSink
from device.capture import DisplayMode, EmulatedDisplayPort
from device.crop_check import CropCheck
from device.hid.descriptors import ABS_MOUSE
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.gadget import HidGadgetWriter, open_node
from device.hid.host import EmulatedHost
from device.hid.mapping import AbsolutePointerMapping, WindowMove
from device.runtime import DeviceRuntime, Fallback
from shaders.preprocess import CropWindow
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights
from tests.device.test_crop_check import AT, Game, H, Scaled, W

SCREEN = (320, 240)
# a point aimed at the window: 30 px right of its left edge, 20 px below its top
TARGET = (AT[0] + 30, AT[1] + 20)


def fraction(pixel: tuple[int, int], screen: tuple[int, int]) -> tuple[float, float]:
    """The screen fraction the host puts at ``pixel`` (its inverse: f * (size - 1))."""
    return pixel[0] / (screen[0] - 1), pixel[1] / (screen[1] - 1)


def test_a_point_keeps_its_place_in_a_moved_and_resized_window():
    start = (AT[0], AT[1], W, H)
    same = WindowMove(start, SCREEN, start, SCREEN)
    fx, fy = fraction(TARGET, SCREEN)
    assert same(fx, fy) == pytest.approx((fx, fy))
    moved = WindowMove(start, SCREEN, (AT[0] + 12, AT[1] + 8, W, H), SCREEN)
    assert moved(fx, fy) == pytest.approx(fraction((TARGET[0] + 12, TARGET[1] + 8), SCREEN))
    scaled = WindowMove(start, SCREEN, (AT[0], AT[1], W * 2, H * 2), SCREEN)
    assert scaled(fx, fy) == pytest.approx(fraction((AT[0] + 60, AT[1] + 40), SCREEN))
    # the screen alone changed mode: the window's pixels stayed, so the fractions change
    bigger = (640, 480)
    mode = WindowMove(start, SCREEN, start, bigger)
    assert mode(fx, fy) == pytest.approx(fraction(TARGET, bigger))
    # carried off the screen: clipped to its edge, never out of the logical range
    off = WindowMove(start, SCREEN, (SCREEN[0] - 10, SCREEN[1] - 10, W, H), SCREEN)
    assert off(fx, fy) == (1.0, 1.0)


def test_the_mapping_sends_the_followed_position_to_the_host():
    host = EmulatedHost(*SCREEN)
    move = WindowMove((AT[0], AT[1], W, H), SCREEN, (AT[0] - 20, AT[1] + 15, W, H), SCREEN)
    mapping = AbsolutePointerMapping(low=0.0, button="click", window=move)
    fx, fy = fraction(TARGET, SCREEN)
    for report in mapping(np.array([fx, fy, 1.0])):
        host.receive(ABS_MOUSE, report.to_bytes())
    assert (host.x, host.y) == (TARGET[0] - 20, TARGET[1] + 15) and host.clicks(1) == 1


def _pointer_device(tmp_path, game, every=1):
    """A device with a crop check and the real HID sink (absolute mouse, click) writing to an
    emulated host's gadget FIFO; a policy that always clicks TARGET."""
    host = EmulatedHost(*SCREEN)
    endpoint = EmulatedGadgetEndpoint(tmp_path / "hidg0", ABS_MOUSE, host)
    sink = HidActionSink(AbsolutePointerMapping(low=0.0, button="click"),
                         HidGadgetWriter(ABS_MOUSE, open_node(endpoint.path)), tap_hold_s=0)
    fx, fy = fraction(TARGET, SCREEN)

    class Conn:
        closed = False

        async def request(self, data, timeout):
            class Reply:
                value = np.array([fx, fy, 1.0])
            return Reply()

        async def close(self, reason):
            self.closed = True

    async def connect():
        return Conn()

    spec = get_preset("miniconv-4")
    encoder = NumpyExecutor(spec, random_weights(spec, np.random.default_rng(0)))
    source = EmulatedDisplayPort(game, DisplayMode(*SCREEN, 60), window_at=AT, realtime=False)
    runtime = DeviceRuntime(source, encoder, sink, connect, deadline_s=1.0,
                            fallback=Fallback("noop"), crop=CropWindow(*AT, W, H),
                            crop_check=CropCheck(every=every))

    def click() -> tuple[int, int]:
        async def main():
            if runtime._conn is None:
                await runtime.connect_first()
            assert await runtime.step() is not None
        asyncio.run(main())
        endpoint.poll()
        return host.x, host.y

    return runtime, source, click, endpoint


def test_clicks_follow_a_window_the_device_finds_moved(tmp_path):
    runtime, source, click, endpoint = _pointer_device(tmp_path, Game(animate=False))
    try:
        assert click() == TARGET
        source.window_at = (AT[0] + 12, AT[1] + 8)
        assert click() == (TARGET[0] + 12, TARGET[1] + 8)  # found on this frame, aimed there
        assert runtime.stats.crop_moves == 1
        assert click() == (TARGET[0] + 12, TARGET[1] + 8)  # and it stays aimed there
    finally:
        runtime.sink.close()
        endpoint.close()


def test_clicks_follow_a_window_drawn_larger(tmp_path):
    game = Scaled(Game(animate=False, seed=3))
    runtime, source, click, endpoint = _pointer_device(tmp_path, game)
    try:
        assert click() == TARGET
        game.scale = 1.1
        x, y = click()
        c = runtime.crop
        assert runtime.stats.crop_moves == 1 and (c.width, c.height) != (W, H)
        # 30 and 20 px into the window, scaled with the window the check found
        assert abs(x - (c.x + 30 * c.width / W)) <= 1 and abs(y - (c.y + 20 * c.height / H)) <= 1
        assert (x, y) != TARGET
    finally:
        runtime.sink.close()
        endpoint.close()


def test_clicks_keep_their_pixels_when_the_screen_changes_mode(tmp_path):
    runtime, source, click, endpoint = _pointer_device(tmp_path, Game(animate=False))
    try:
        assert click() == TARGET
        source.mode = DisplayMode(640, 480, 60)  # the window stays at AT on a larger screen
        endpoint.host.width, endpoint.host.height = 640, 480
        assert click() == TARGET  # without following, the same fractions land at 2x
    finally:
        runtime.sink.close()
        endpoint.close()
