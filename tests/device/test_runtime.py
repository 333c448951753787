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
