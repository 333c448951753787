"""The device run loop against a real bridge server on loopback: deadlines, fallback, server
restarts and lost signal, with every decision accounted for."""

import asyncio
import functools

import numpy as np

from bridge import connect_tcp, serve_tcp
from device.capture import DisplayMode, EmulatedDisplayPort
from device.runtime import DeviceRuntime, Fallback
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights


def make_runtime(port, actions, deadline_s=0.05, fallback=None):
    spec = get_preset("miniconv-4")
    encoder = NumpyExecutor(spec, random_weights(spec, np.random.default_rng(0)))
    source = EmulatedDisplayPort(lambda: np.zeros((84, 84, 3), np.uint8),
                                 DisplayMode(160, 120, 60), realtime=False)
    connect = functools.partial(connect_tcp, "127.0.0.1", port, device_id="dev", key=None,
                                timeout=1)
    return DeviceRuntime(source, encoder, actions.append, connect, deadline_s=deadline_s,
                         fallback=fallback or Fallback("noop", noop_action=-1),
                         backoff_initial_s=0.02, backoff_max_s=0.05), source


def accounted(stats):
    return stats.actions + stats.timeouts + stats.disconnected == stats.decisions


def test_missed_deadlines_use_the_fallback_and_are_counted():
    async def handler(session, data):
        if data.seq % 3 == 0:
            await asyncio.sleep(0.2)  # misses the 50 ms deadline
        return int(data.seq)

    async def main():
        srv = await serve_tcp("127.0.0.1", 0, handler, keys=None)
        actions = []
        rt, _ = make_runtime(srv.port, actions)
        await rt.connect_first()
        await rt.run(9)
        await asyncio.sleep(0.3)  # late ACTIONs arrive and are dropped, not queued
        late = rt._conn.late_actions
        await rt.close()
        srv.close()
        return rt.stats, actions, late

    stats, actions, late = asyncio.run(main())
    assert stats.timeouts == 3 and stats.actions == 6 and accounted(stats)
    assert actions == [1, 2, -1, 4, 5, -1, 7, 8, -1] and late == 3


def test_the_device_survives_a_server_restart_and_reconnects():
    async def main():
        srv = await serve_tcp("127.0.0.1", 0, lambda s, d: 7, keys=None)
        port = srv.port
        actions = []
        rt, _ = make_runtime(port, actions, fallback=Fallback("hold"))
        await rt.connect_first()
        await rt.run(3)
        srv.close()
        await srv.wait_closed()
        await rt.run(6)  # server gone: decisions go on with the held action
        srv2 = await serve_tcp("127.0.0.1", port, lambda s, d: 9, keys=None)
        for _ in range(100):
            await rt.step()
            if actions[-1] == 9:
                break
            await asyncio.sleep(0.01)
        await rt.close()
        srv2.close()
        return rt.stats, actions

    stats, actions = asyncio.run(main())
    assert actions[:3] == [7, 7, 7] and set(actions[3:-1]) <= {7} and actions[-1] == 9
    assert stats.disconnected >= 1 and stats.reconnects == 1 and accounted(stats)


def test_no_signal_pauses_decisions_without_losing_any():
    async def main():
        srv = await serve_tcp("127.0.0.1", 0, lambda s, d: 1, keys=None)
        actions = []
        rt, source = make_runtime(srv.port, actions)
        await rt.connect_first()
        await rt.run(2)
        source.unplug()
        assert await rt.step() is None
        source.plug()
        await rt.run(4)
        await rt.close()
        srv.close()
        return rt.stats

    stats = asyncio.run(main())
    assert stats.no_signal == 1 and stats.decisions == 4 and accounted(stats)


class _Resizing:
    """A capture whose host switches mode after `switch_after` frames (the frames change
    size, as a V4L2 source reports a new resolution)."""

    def __init__(self, switch_after):
        self.switch_after = switch_after
        self.i = 0

    async def next_frame(self):
        from device.capture.source import CapturedFrame

        h, w = (48, 64) if self.i < self.switch_after else (96, 128)
        rng = np.random.default_rng(self.i)
        self.i += 1
        return CapturedFrame(rng.integers(0, 256, (h, w, 4), np.uint8), self.i - 1, 0.0)

    def close(self):
        pass


def test_a_mode_change_rederives_the_crop_and_restarts_the_frame_stack():
    from shaders.preprocess import CropWindow

    spec = get_preset("miniconv-4")
    weights = random_weights(spec, np.random.default_rng(0))
    sent = []
    crops = []

    async def handler(session, data):
        sent.append(np.array(data.body.data))
        return 0

    def rule(height, width):
        crops.append((height, width))
        return CropWindow(0, 0, width // 2, height // 2)

    async def main():
        srv = await serve_tcp("127.0.0.1", 0, handler, keys=None)
        connect = functools.partial(connect_tcp, "127.0.0.1", srv.port, device_id="dev",
                                    key=None, timeout=1)
        rt = DeviceRuntime(_Resizing(3), NumpyExecutor(spec, weights), lambda a: None, connect,
                           deadline_s=1.0, crop=rule)
        await rt.connect_first()
        await rt.run(5)
        await rt.close()
        srv.close()
        return rt

    rt = asyncio.run(main())
    assert rt.stats.mode_changes == 1 and crops == [(48, 64), (96, 128)]
    assert rt.crop == CropWindow(0, 0, 64, 48)
    # frame 3 is the first of the new mode: encoded as if the stack had just been started
    fresh = NumpyExecutor(spec, weights)
    src = _Resizing(3)
    frames = [asyncio.run(src.next_frame()).pixels for _ in range(4)]
    np.testing.assert_array_equal(sent[3], fresh.push_frame(frames[3], CropWindow(0, 0, 64, 48)))
    stale = NumpyExecutor(spec, weights)
    for f in frames[:3]:
        stale.push_frame(f, CropWindow(0, 0, 32, 24))
    assert not np.array_equal(sent[3], stale.push_frame(frames[3], CropWindow(0, 0, 64, 48)))


class _Frames:
    """A capture delivering the given pictures in turn (the host's screen, stale or new)."""

    def __init__(self, pictures, pause_s=0.0):
        self.pictures = list(pictures)
        self.pause_s = pause_s
        self.i = 0

    async def next_frame(self):
        from device.capture.source import CapturedFrame

        if self.pause_s:
            await asyncio.sleep(self.pause_s)
        picture = self.pictures[min(self.i, len(self.pictures) - 1)]
        self.i += 1
        return CapturedFrame(picture.copy(), self.i - 1, 0.0)

    def close(self):
        pass


def _pictures(*seeds):
    return [np.random.default_rng(s).integers(0, 256, (48, 64, 3), np.uint8) for s in seeds]


def test_skip_repeats_decides_once_per_new_picture_and_again_after_the_hold():
    async def main(source, skip_s, steps):
        srv = await serve_tcp("127.0.0.1", 0, lambda s, d: 1, keys=None)
        actions = []
        rt, _ = make_runtime(srv.port, actions)
        rt.source, rt.skip_repeats_s = source, skip_s
        await rt.connect_first()
        for _ in range(steps):
            await rt.step()
        await rt.close()
        srv.close()
        return rt.stats

    a, b, c = _pictures(1, 2, 3)
    # a stale picture between new ones (the host had not drawn the last key yet): skipped
    stats = asyncio.run(main(_Frames([a, a, b, b, b, c]), 10.0, 6))
    assert stats.decisions == 3 and stats.repeats_skipped == 3
    assert stats.summary()["repeats_skipped"] == 3
    # off (the default): every frame is decided on
    stats = asyncio.run(main(_Frames([a, a, b]), 0.0, 3))
    assert stats.decisions == 3 and stats.repeats_skipped == 0
    # a picture that stays (an action that changed nothing) is decided on again after the hold
    stats = asyncio.run(main(_Frames([a, a, a, a], pause_s=0.6), 1.0, 4))
    assert stats.decisions == 2 and stats.repeats_skipped == 2
