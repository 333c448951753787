"""The handler interface behind one `PolicyServer`, on real loopback sockets: per-session
state, open/close, answers now or later, batches, rejections, crashes, metrics, auth, UDP."""

from __future__ import annotations

import asyncio
import io
import json

import numpy as np
import pytest

from bridge import (
    Action,
    ConnectionClosed,
    Data,
    RemoteError,
    Vector,
    connect_tcp,
    connect_udp,
    generate_key,
)
from trainer.library.serve.handler import BatchHandler, Handler, Session
from trainer.library.serve.policy_server import PolicyServer


class Counter(Handler):
    """Answers each DATA with how many this session has sent; rejects negative vectors."""

    kind = "counter"

    def __init__(self) -> None:
        self.opened: list[str | None] = []
        self.closed: list[tuple[str | None, int]] = []

    def open(self, session: Session) -> dict:
        self.opened.append(session.device_id)
        return {"n": 0}

    def close(self, session: Session) -> None:
        self.closed.append((session.device_id, session.state["n"]))

    def handle(self, session: Session, data: Data) -> int:
        if float(data.body.data.sum()) < 0:
            raise ValueError(f"vector sum {float(data.body.data.sum())} is below 0")
        if float(data.body.data.sum()) > 100:
            raise KeyError("no such thing")
        session.state["n"] += 1
        return session.state["n"]

    def summary(self) -> dict:
        return {"open_now": len(self.opened) - len(self.closed)}


class Twice(Handler):
    """Answers on its own schedule: two ACTIONs a little later, nothing at once."""

    kind = "twice"

    def handle(self, session: Session, data: Data) -> None:
        loop = asyncio.get_running_loop()
        for i in (1, 2):
            reply = Action(data.stream_id, data.seq, i, data.t_send_ns, 0, 0)
            loop.call_later(0.01 * i, session.send, reply)
        return None


class Summer(BatchHandler):
    kind = "summer"

    def __init__(self) -> None:
        self.batches: list[int] = []

    def prepare(self, session: Session, data: Data) -> float:
        return float(data.body.data.sum())

    def run_batch(self, items: list[float]) -> list[int]:
        self.batches.append(len(items))
        return [int(x) for x in items]


async def _serving(server: PolicyServer, body, transport: str = "tcp", keys=None):
    listener = await server.listen(transport, "127.0.0.1", 0, keys=keys)
    try:
        return await body(listener.port)
    finally:
        listener.close()
        await listener.wait_closed()
        server.close()


def _vec(*values: float) -> Vector:
    return Vector(np.array(values, np.float32))


def test_each_session_keeps_its_own_state_from_open_to_close():
    handler = Counter()
    server = PolicyServer(handler)

    async def body(port):
        a = await connect_tcp("127.0.0.1", port, device_id="a", key=None)
        b = await connect_tcp("127.0.0.1", port, device_id="b", key=None)
        got = [(await a.request(Data(0, i, _vec(1)))).value for i in range(3)]
        got.append((await b.request(Data(0, 0, _vec(1)))).value)
        await a.close()
        await b.close()
        for _ in range(100):
            if not server.sessions:
                break
            await asyncio.sleep(0.01)
        return got

    assert asyncio.run(_serving(server, body)) == [1, 2, 3, 1]
    assert handler.opened == ["a", "b"]
    assert sorted(handler.closed) == [("a", 3), ("b", 1)]
    assert server.sessions == {} and server.metrics.sessions_opened == 2


def test_a_rejected_packet_ends_only_its_session_with_the_reason():
    server = PolicyServer(Counter())

    async def body(port):
        good = await connect_tcp("127.0.0.1", port, device_id="good", key=None)
        bad = await connect_tcp("127.0.0.1", port, device_id="bad", key=None)
        with pytest.raises(RemoteError, match="MALFORMED: vector sum -2.0 is below 0"):
            await bad.request(Data(0, 1, _vec(-2)), timeout=5)
        crash = await connect_tcp("127.0.0.1", port, device_id="crash", key=None)
        with pytest.raises(RemoteError, match="INTERNAL: counter handler failed: KeyError"):
            await crash.request(Data(0, 1, _vec(500)), timeout=5)
        answers = [(await good.request(Data(0, i, _vec(1)), timeout=5)).value for i in range(2)]
        await good.close()
        return answers

    assert asyncio.run(_serving(server, body)) == [1, 2]
    assert (server.metrics.rejected, server.metrics.failed, server.metrics.requests) == (1, 1, 2)


def test_a_handler_may_answer_later_and_more_than_once():
    server = PolicyServer(Twice())

    async def body(port):
        async with await connect_tcp("127.0.0.1", port, device_id="t", key=None) as c:
            await c.send(Data(3, 9, _vec(0)))
            return [await asyncio.wait_for(c.recv(), 5) for _ in range(2)]

    replies = asyncio.run(_serving(server, body))
    assert [(r.stream_id, r.seq, r.value) for r in replies] == [(3, 9, 1), (3, 9, 2)]


def test_a_batch_handler_is_fed_through_the_batcher():
    handler = Summer()
    server = PolicyServer(handler, max_batch=16, max_delay_s=1.0)

    async def body(port):
        conns = [await connect_tcp("127.0.0.1", port, device_id=f"d{i}", key=None)
                 for i in range(6)]
        alone = [(await c.request(Data(0, 0, _vec(i)))).value for i, c in enumerate(conns)]
        together = await asyncio.gather(*[c.request(Data(0, 1, _vec(i, 1)))
                                          for i, c in enumerate(conns)])
        for c in conns:
            await c.close()
        return alone, [r.value for r in together]

    alone, together = asyncio.run(_serving(server, body))
    assert alone == list(range(6)) and together == [i + 1 for i in range(6)]
    assert handler.batches == [1] * 6 + [6]


def test_metrics_are_json_lines_with_the_handlers_own_figures():
    out = io.StringIO()
    server = PolicyServer(Summer(), metrics_out=out, metrics_interval_s=0.0)

    async def body(port):
        async with await connect_tcp("127.0.0.1", port, device_id="m", key=None) as c:
            for i in range(3):
                await c.request(Data(0, i, _vec(i)))

    asyncio.run(_serving(server, body))
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    batches = [r for r in records if r["type"] == "batch"]
    summaries = [r for r in records if r["type"] == "summary"]
    assert [b["size"] for b in batches] == [1, 1, 1]
    assert summaries[-1]["requests"] == 3 and summaries[-1]["handler"] == "summer"
    assert summaries[-1]["batches"] == 3 and summaries[-1]["batch_size_mean"] == 1.0


def test_keys_are_checked_on_hello_and_udp_serves_the_same_handler():
    key = generate_key()
    server = PolicyServer(Counter())

    async def body(port):
        with pytest.raises((RemoteError, ConnectionClosed)):
            await connect_tcp("127.0.0.1", port, device_id="dev", key=generate_key())
        async with await connect_tcp("127.0.0.1", port, device_id="dev", key=key) as c:
            return (await c.request(Data(0, 0, _vec(1)))).value

    assert asyncio.run(_serving(server, body, keys={"dev": key})) == 1

    async def udp_body(port):
        conn = await connect_udp("127.0.0.1", port, device_id="u", key=None, timeout=1.0,
                                 attempts=5)
        try:
            return [(await conn.request(Data(0, i, _vec(1)), timeout=2)).value for i in range(2)]
        finally:
            await conn.close()

    assert asyncio.run(_serving(PolicyServer(Counter()), udp_body, "udp")) == [1, 2]


def test_listen_names_a_bad_transport():
    with pytest.raises(ValueError, match="transport = 'sctp': must be one of tcp, udp, unix"):
        asyncio.run(PolicyServer(Counter()).listen("sctp"))
