"""The batching rule: a lone request goes at once; batches form only from requests in hand or
from sessions known to be sending, and never wait longer than max_delay."""

from __future__ import annotations

import asyncio

import pytest

from trainer.library.serve.batcher import BatchRecord, DynamicBatcher


class Recorder:
    def __init__(self) -> None:
        self.batches: list[list[int]] = []
        self.records: list[BatchRecord] = []

    def run(self, items: list[int]) -> list[int]:
        self.batches.append(list(items))
        return [10 * i for i in items]


def _batcher(rec: Recorder, **kw) -> DynamicBatcher:
    return DynamicBatcher(rec.run, on_batch=rec.records.append, **kw)


def test_a_lone_request_is_dispatched_at_once_whatever_the_delay():
    rec = Recorder()

    async def main():
        b = _batcher(rec, max_batch=64, max_delay_s=30.0)
        results = [await b.submit(i, key="only") for i in range(5)]
        b.close()
        return results

    assert asyncio.run(asyncio.wait_for(main(), 5)) == [0, 10, 20, 30, 40]
    assert rec.batches == [[0], [1], [2], [3], [4]]
    assert all(r.size == 1 and r.queue_ms < 50 for r in rec.records)  # not the 30 s window


def test_requests_in_hand_together_are_one_batch_up_to_max_batch():
    rec = Recorder()

    async def main():
        b = _batcher(rec, max_batch=4, max_delay_s=30.0)
        futures = [b.submit(i, key=i) for i in range(8)]  # all queued before the loop runs
        results = await asyncio.gather(*futures)
        b.close()
        return results

    assert asyncio.run(asyncio.wait_for(main(), 5)) == [10 * i for i in range(8)]
    assert rec.batches == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert all(r.queue_ms < 50 for r in rec.records)


def test_a_forming_batch_waits_for_active_sessions_then_goes_when_all_are_in():
    rec = Recorder()

    async def main():
        b = _batcher(rec, max_batch=64, max_delay_s=5.0)
        await asyncio.gather(b.submit(0, key="a"), b.submit(1, key="b"))  # both active now
        first = b.submit(2, key="a")
        await asyncio.sleep(0.05)
        assert not first.done() and b.expected() == 1  # "b" is expected, so "a" waits
        second = b.submit(3, key="b")
        results = await asyncio.gather(first, second)
        b.close()
        return results

    assert asyncio.run(asyncio.wait_for(main(), 5)) == [20, 30]
    assert rec.batches == [[0, 1], [2, 3]]
    assert 40 <= rec.records[1].queue_ms < 4000  # waited for "b", not for the window


def test_waiting_is_bounded_by_max_delay_and_ended_sessions_are_not_waited_for():
    rec = Recorder()

    async def main():
        b = _batcher(rec, max_batch=64, max_delay_s=0.1)
        await asyncio.gather(b.submit(0, key="a"), b.submit(1, key="b"),
                             b.submit(2, key="c"))
        await b.submit(3, key="a")  # "b" and "c" never send: waited max_delay
        b.forget("b")
        b.forget("c")
        await b.submit(4, key="a")  # nobody else active: at once
        b.close()

    asyncio.run(asyncio.wait_for(main(), 5))
    assert rec.batches == [[0, 1, 2], [3], [4]]
    assert 90 <= rec.records[1].queue_ms < 1000
    assert rec.records[2].queue_ms < 50


def test_zero_delay_never_waits_and_sessions_expire_after_the_active_window():
    rec = Recorder()

    async def main():
        b = _batcher(rec, max_batch=64, max_delay_s=0.0)
        await asyncio.gather(b.submit(0, key="a"), b.submit(1, key="b"))
        await b.submit(2, key="a")
        waiting = _batcher(rec, max_batch=64, max_delay_s=10.0, active_window_s=0.05)
        await asyncio.gather(waiting.submit(3, key="a"), waiting.submit(4, key="b"))
        await asyncio.sleep(0.1)  # "b" has been quiet longer than the active window
        assert waiting.expected() == 0
        await waiting.submit(5, key="a")
        b.close()
        waiting.close()

    asyncio.run(asyncio.wait_for(main(), 5))
    assert rec.batches == [[0, 1], [2], [3, 4], [5]]
    assert rec.records[1].queue_ms < 50 and rec.records[3].queue_ms < 50


def test_a_failing_batch_fails_its_requests_only():
    calls = []

    def run(items):
        calls.append(items)
        if -1 in items:
            raise RuntimeError("bad item")
        return items

    async def main():
        b = DynamicBatcher(run, max_batch=8, max_delay_s=0.0)
        with pytest.raises(RuntimeError, match="bad item"):
            await b.submit(-1, key="x")
        assert await b.submit(7, key="x") == 7
        b.close()

    asyncio.run(main())
    assert calls == [[-1], [7]]


def test_bad_settings_name_the_field():
    with pytest.raises(ValueError, match="max_batch = 0: must be >= 1"):
        DynamicBatcher(lambda x: x, max_batch=0)
    with pytest.raises(ValueError, match="max_delay_s = -1: must be >= 0"):
        DynamicBatcher(lambda x: x, max_delay_s=-1)
    with pytest.raises(ValueError, match="active_window_s = 0: must be > 0"):
        DynamicBatcher(lambda x: x, active_window_s=0)
