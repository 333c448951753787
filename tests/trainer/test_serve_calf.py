"""The CALF ticked service as a `PolicyServer` handler on loopback: the reset observation is
answered at once, later ones once a control period from the newest arrival, stale ones are
dropped, and a body that is not a state vector ends the session."""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np
import pytest

from bridge import Data, FeatureMap, RemoteError, Vector, connect_tcp
from trainer.commands import calf
from trainer.lab.calf.realtime import TickedPolicy
from trainer.library.serve.policy_server import PolicyServer


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("calf") / "tiny"
    p = argparse.ArgumentParser()
    calf.add_arguments(p)
    assert calf.run(p.parse_args(["train", "--regime", "baseline", "--seeds", "0", "--steps",
                                  "64", "--n-envs", "1", "--set", "n_steps=64", "--out",
                                  str(out), "--quiet"])) == 0
    return out / "seed0"


def test_ticks_once_a_period_from_the_newest_observation(run_dir):
    handler = TickedPolicy.load(run_dir)
    period_s = handler.describe()["period_ms"] / 1e3
    server = PolicyServer(handler)
    obs = np.zeros(4, np.float32)

    async def body() -> tuple[list, list[float], int]:
        listener = await server.listen("tcp", "127.0.0.1", 0)
        try:
            async with await connect_tcp("127.0.0.1", listener.port, device_id="env",
                                         key=None) as c:
                t0 = time.monotonic()
                await c.send(Data(1, 0, Vector(obs)))
                first = await asyncio.wait_for(c.recv(), 5)
                times = [time.monotonic() - t0]
                await c.send(Data(1, 2, Vector(obs + 0.01)))
                await c.send(Data(1, 1, Vector(obs)))  # older than seq 2: dropped
                replies = [first]
                while len(replies) < 4:
                    replies.append(await asyncio.wait_for(c.recv(), 5))
                    times.append(time.monotonic() - t0)
                with pytest.raises(RemoteError, match="MALFORMED: DATA body FeatureMap is not"):
                    await c.request(Data(1, 3, FeatureMap(np.zeros((1, 1, 4), np.uint8), 1.0)),
                                    timeout=5)
            ended = handler.decisions
            await asyncio.sleep(3 * period_s)
            return replies, times, handler.decisions - ended
        finally:
            listener.close()
            await listener.wait_closed()
            server.close()

    replies, times, after_end = asyncio.run(body())
    assert [(r.stream_id, r.seq) for r in replies] == [(1, 0), (1, 2), (1, 2), (1, 2)]
    assert times[0] < period_s  # the reset observation is answered at once
    gaps = np.diff(times[1:])
    assert np.all(gaps > 0.5 * period_s) and np.all(gaps < 3 * period_s)
    # the session has ended: its ticks stopped with it
    assert after_end == 0 and server.sessions == {}
