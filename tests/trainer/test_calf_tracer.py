"""LatencyTracer: records from bridge timestamps, trace round trip, and shim fidelity (KS)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
from scipy import stats

from bridge import Action, Data, Vector, connect_udp, serve_udp
from trainer.lab.calf.virtual_clock import virtual_clock
from trainer.library.net import BernoulliLoss, EdgeModel, LinkModel, NormalDelay, TraceDelay
from trainer.library.net.tracer import LatencyTracer, trace_edge
from trainer.library.net.wallclock import WallClockShim

MS = 1_000_000


def synthetic_tracer() -> LatencyTracer:
    """Five DATA; the third is never answered; latencies known exactly."""
    tr = LatencyTracer()
    body = Vector([0.0])
    for seq in range(5):
        t_send = 1_000 * MS + seq * 20 * MS
        tr.data_sent(Data(1, seq, body, t_send))
        if seq == 2:
            continue
        t_recv = t_send + (10 + seq) * MS
        t_reply = t_recv + 1 * MS
        tr.action_received(Action(1, seq, 0, t_send, t_recv, t_reply), t_reply + (30 + seq) * MS)
    return tr


def test_records_use_each_timestamp() -> None:
    tr = synthetic_tracer()
    up = tr.uplink_records()
    assert [r.latency_ms for r in up] == [10.0, 11.0, None, 13.0, 14.0]
    assert [r.lost for r in up] == [False, False, True, False, False]
    assert [r.t for r in up] == [0.0, 20.0, 40.0, 60.0, 80.0]
    assert [r.latency_ms for r in tr.downlink_records()] == [30.0, 31.0, 33.0, 34.0]
    np.testing.assert_allclose(tr.round_trips_ms(), [40, 42, 46, 48])


def test_without_a_shared_clock_one_way_is_half_the_round_trip() -> None:
    tr = LatencyTracer(shared_clock=False)
    tr.data_sent(Data(1, 0, Vector([0.0]), 0))
    tr.action_received(Action(1, 0, 0, 0, 5_000 * MS, 5_002 * MS), 50 * MS)  # other clock
    assert tr.uplink_records()[0].latency_ms == tr.downlink_records()[0].latency_ms == 24.0


def test_trace_round_trip_replays_in_the_virtual_clock_shim(tmp_path) -> None:
    import gymnasium as gym

    up_path, down_path = synthetic_tracer().write(tmp_path)
    edge = trace_edge(up_path, down_path)
    assert isinstance(edge.uplink.delay, TraceDelay)
    assert edge.uplink.delay.latencies_ms == (10.0, 11.0, 13.0, 14.0)
    assert edge.uplink.loss.lost == (False, False, True, False, False)
    assert edge.downlink.delay.latencies_ms == (30.0, 31.0, 33.0, 34.0)
    env = virtual_clock(gym.make("CartPole-v1"), edge, period_ms=20.0)
    env.reset(seed=0)
    ages = [env.step(0)[4]["calf"]["obs_age_ms"] for _ in range(8)]
    assert max(ages) > 0 and min(ages) >= 0  # trace delays are applied
    WallClockShim(("127.0.0.1", 9), edge)  # the wall-clock shim takes the same model


async def _through_shim(edge: EdgeModel, n: int, spacing_s: float) -> LatencyTracer:
    server = await serve_udp("127.0.0.1", 0, lambda session, data: 0, keys=None)
    tracer = LatencyTracer()
    try:
        async with WallClockShim(server.address[:2], edge, protocol="udp", seed=11) as shim:
            conn = await connect_udp(*shim.address, device_id="t", key=None, attempts=20,
                                     timeout=0.3)

            async def pump() -> None:
                while True:
                    packet = await conn.recv()
                    if isinstance(packet, Action):
                        tracer.action_received(packet, time.monotonic_ns())

            task = asyncio.ensure_future(pump())
            body = Vector([1.0, 2.0])
            for seq in range(n):
                data = Data(1, seq, body)
                tracer.data_sent(data)
                await conn.send(data)
                await asyncio.sleep(spacing_s)
            await asyncio.sleep(0.6)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await conn.close()
    finally:
        server.close()
    return tracer


def test_wall_clock_shim_delivers_the_delays_of_its_model() -> None:
    # The event loop adds its own scheduling latency (2-10 ms on a loaded 2-core host):
    # measure it through an unimpaired shim first and compare against the shifted model.
    calib = asyncio.run(_through_shim(EdgeModel(), 80, 0.004))
    overhead = float(np.median([r.latency_ms for r in calib.uplink_records() if not r.lost]))
    assert 0 <= overhead < 30
    up_link = LinkModel(NormalDelay(100.0, 30.0), BernoulliLoss(0.1))
    down_link = LinkModel(NormalDelay(80.0, 25.0))
    tracer = asyncio.run(_through_shim(EdgeModel(up_link, down_link), 250, 0.004))
    up = tracer.uplink_records()
    lat_up = np.array([r.latency_ms for r in up if not r.lost]) - overhead
    lat_down = np.array([r.latency_ms for r in tracer.downlink_records()]) - overhead
    # Loss is drawn from the seeded model; loopback UDP adds none of its own.
    assert 0.05 < np.mean([r.lost for r in up]) < 0.16
    ks_up = stats.kstest(lat_up, stats.norm(100.0, 30.0).cdf)
    ks_down = stats.kstest(lat_down, stats.norm(80.0, 25.0).cdf)
    # Tolerant: the loop's extra latency varies by a millisecond or two with host load.
    assert ks_up.statistic < 0.2, ks_up
    assert ks_down.statistic < 0.2, ks_down
    # and the check can fail: a model 40 ms off is rejected
    assert stats.kstest(lat_up, stats.norm(140.0, 30.0).cdf).statistic > 0.35
