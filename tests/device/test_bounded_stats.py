"""Bounded by construction: the run's samples stay fixed-size however long it runs, and an
INFO-level log of a long run says what changed, not what every decision did."""

import asyncio
import functools
import logging

import numpy as np
import pytest

from bridge import connect_tcp, serve_tcp
from device.actuate import LogSink
from device.bounded import DEFAULT_CAPACITY, RateLimit, RingBuffer
from device.capture import DisplayMode, EmulatedDisplayPort
from device.hid.descriptors import KEYBOARD
from device.hid.reports import KeyboardReport
from device.runtime import DeviceRuntime, Fallback, RunStats


def test_a_ring_buffer_never_holds_more_than_its_capacity():
    ring = RingBuffer(1000)
    nbytes = ring.nbytes
    rng = np.random.default_rng(0)
    values = rng.exponential(10.0, 100_000)
    for v in values:
        ring.append(float(v))
        assert len(ring) <= 1000
    assert len(ring) == 1000 and ring.count == 100_000 and ring.nbytes == nbytes == 8000
    # exact over its window: the last 1000 samples, oldest first
    np.testing.assert_array_equal(ring.values(), values[-1000:])
    for q in (50, 95, 99):
        assert ring.percentile(q) == pytest.approx(float(np.percentile(values[-1000:], q)))
    assert ring.quantiles()["p99"] == pytest.approx(float(np.percentile(values[-1000:], 99)))
    assert ring.median() == pytest.approx(float(np.median(values[-1000:])))


def test_a_ring_buffer_hands_back_its_latest_samples_across_the_wrap():
    ring = RingBuffer(4, range(6))
    assert list(ring) == [2.0, 3.0, 4.0, 5.0]
    assert ring.last(3).tolist() == [3.0, 4.0, 5.0] and ring.last(99).tolist() == list(ring)
    assert ring.last(0).size == 0 and RingBuffer(3).percentile(50) is None
    with pytest.raises(ValueError, match="capacity"):
        RingBuffer(0)


def test_run_stats_keep_their_summary_and_take_a_list():
    stats = RunStats(decisions=3, latency_ms=[1.0, 2.0, 3.0], encode_ms=[0.5, 0.7, 0.9])
    assert isinstance(stats.latency_ms, RingBuffer)
    s = stats.summary()
    assert s["latency_ms_p50"] == 2.0 and s["latency_ms_p95"] == pytest.approx(2.9)
    assert s["encode_ms_median"] == 0.7
    empty = RunStats().summary()
    assert empty["latency_ms_p50"] is None and empty["encode_ms_median"] is None
    assert RunStats().latency_ms.capacity == DEFAULT_CAPACITY


def test_a_rate_limit_lets_a_repeat_through_once_per_interval_and_counts_the_rest():
    now = [0.0]
    limit = RateLimit(60.0, clock=lambda: now[0])
    assert limit.allow("k") == 0
    assert [limit.allow("k") for _ in range(5)] == [None] * 5
    now[0] = 61.0
    assert limit.allow("k") == 5 and limit.allow("other") == 0
    limit.reset("k")
    assert limit.allow("k") == 0


def _runtime(port: int, sink, deadline_s: float = 0.05) -> DeviceRuntime:
    source = EmulatedDisplayPort(lambda: np.zeros((8, 8, 3), np.uint8),
                                 DisplayMode(16, 12, 60), realtime=False)
    connect = functools.partial(connect_tcp, "127.0.0.1", port, device_id="dev", key=None,
                                timeout=1)
    return DeviceRuntime(source, None, sink, connect, deadline_s=deadline_s,
                         fallback=Fallback("noop", noop_action=0),
                         backoff_initial_s=0.02, backoff_max_s=0.05)


def _run(decisions: int, handler, sink, stats: RunStats | None = None,
         deadline_s: float = 0.05) -> RunStats:
    async def main() -> RunStats:
        srv = await serve_tcp("127.0.0.1", 0, handler, keys=None)
        rt = _runtime(srv.port, sink, deadline_s)
        if stats is not None:
            rt.stats = stats
        await rt.connect_first()
        await rt.run(decisions)
        await rt.close()
        srv.close()
        return rt.stats

    return asyncio.run(main())


def test_the_runtime_stats_stay_the_same_size_over_a_long_run():
    small = RunStats(latency_ms=RingBuffer(64), encode_ms=RingBuffer(64))
    before = (small.latency_ms.nbytes, small.encode_ms.nbytes)
    stats = _run(2_000, lambda s, d: 1, lambda action: None, stats=small)
    assert stats.decisions == stats.actions == 2_000
    assert stats.latency_ms.count == stats.encode_ms.count == 2_000
    assert len(stats.latency_ms) == len(stats.encode_ms) == 64
    assert (stats.latency_ms.nbytes, stats.encode_ms.nbytes) == before
    assert stats.summary()["latency_ms_p95"] >= stats.summary()["latency_ms_p50"] > 0


def test_an_info_log_of_a_1000_decision_run_has_a_constant_number_of_lines(caplog):
    async def flapping(session, data):
        if data.seq % 100 == 0:
            await asyncio.sleep(0.6)  # misses the 0.25 s deadline: fallback entered, then left
        return 1

    caplog.set_level(logging.DEBUG, logger="device")
    # the deadline is far above a loopback answer on a loaded machine and far below the sleep,
    # so exactly the ten slow answers miss it
    stats = _run(1_000, flapping, LogSink(), deadline_s=0.25)
    assert stats.decisions == 1_000 and stats.timeouts == 10
    info = [r for r in caplog.records if r.levelno >= logging.INFO]
    debug_actions = [r for r in caplog.records
                     if r.levelno == logging.DEBUG and r.getMessage().startswith("action")]
    assert len(debug_actions) == 1_000  # every decision is still there at DEBUG
    assert not any(r.getMessage().startswith("action") for r in info)
    # connect, and fallback entered/left once each: their 9 repeats went to DEBUG
    messages = [r.getMessage() for r in info]
    assert len(info) <= 5, messages
    assert sum("fallback 'noop' entered" in m for m in messages) == 1
    assert sum("fallback left" in m for m in messages) == 1


def test_the_emulated_host_trims_the_events_it_has_read(tmp_path):
    gym = pytest.importorskip("gymnasium")
    from device.hid.mapping import KEY_RIGHT
    from trainer.hosts.emulation.gym_host import GymHost

    host = GymHost(gym.make("CartPole-v1"), tmp_path / "hidg0")
    try:
        host.endpoint.poll = lambda: 0  # the reports arrive below, decoded
        for _ in range(500):
            host.hid.receive(KEYBOARD, KeyboardReport(keys=(KEY_RIGHT,)).to_bytes())
            host.hid.receive(KEYBOARD, KeyboardReport().to_bytes())
            host.pump()
            assert len(host.hid.events) == 0
        assert host.steps == 500
    finally:
        host.close()
