"""The policy server serving a trained head on real loopback sockets: batching, both modes,
bad peers."""

import asyncio

import numpy as np
import pytest

from bridge import (
    ConnectionClosed,
    Data,
    FeatureMap,
    Frame,
    PixelFormat,
    RemoteError,
    connect_tcp,
)
from shaders.preprocess import preprocess_frame
from trainer.library.serve.heads import HeadHandler, PolicyHead
from trainer.library.serve.policy_server import PolicyServer
from trainer.library.training import TrainConfig, train


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(TrainConfig(steps=128, out=str(out), n_envs=2, progress=False, tensorboard=False))
    return PolicyHead.load(out)


async def _with_server(server: PolicyServer, body):
    srv = await server.listen("tcp", "127.0.0.1", 0)
    try:
        return await body(srv.port)
    finally:
        srv.close()
        await srv.wait_closed()


def test_split_mode_batches_devices_and_answers_what_the_head_computes(head):
    rng = np.random.default_rng(0)
    maps = rng.integers(0, 256, (24, *head.feature_shape), np.uint8)
    expected = head.act_features(maps)
    server = PolicyServer(HeadHandler(head, "split"), max_batch=8, max_delay_s=0.5)

    async def body(port):
        conns = [await connect_tcp("127.0.0.1", port, device_id=f"d{i}", key=None)
                 for i in range(24)]
        for c in conns:  # one request each, alone: every device is now known to be active
            await c.request(Data(0, 0, FeatureMap(maps[0], 1 / 255)))
        replies = await asyncio.gather(*[c.request(Data(0, 1, FeatureMap(maps[i], 1 / 255)))
                                         for i, c in enumerate(conns)])
        for c in conns:
            await c.close()
        return [r.value for r in replies]

    got = asyncio.run(_with_server(server, body))
    assert got == [int(a) for a in expected]
    sizes = list(server.metrics.batch_sizes)
    assert sizes[:24] == [1] * 24  # a lone request is answered alone
    assert sizes[24:] == [8, 8, 8]  # together, they wait for each other up to max_batch
    assert server.metrics.requests == 48


def test_server_only_mode_stacks_raw_frames_per_session(head):
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (3, 120, 90, 4), np.uint8)
    server = PolicyServer(HeadHandler(head, "server-only"))
    spec = head.spec
    small = [preprocess_frame(f, spec.height, spec.width)[..., :3] for f in frames]
    stacks = [np.concatenate([small[0]] * 3, -1),
              np.concatenate([small[0], small[0], small[1]], -1),
              np.concatenate(small, -1)]
    expected = head.act_observations(np.stack(stacks))

    async def body(port):
        async with await connect_tcp("127.0.0.1", port, device_id="d", key=None) as c:
            return [(await c.request(Data(0, i, Frame(f, PixelFormat.RGBA8)))).value
                    for i, f in enumerate(frames)]

    assert asyncio.run(_with_server(server, body)) == [int(a) for a in expected]


def test_a_wrong_feature_shape_gets_an_error_and_others_keep_their_answers(head):
    server = PolicyServer(HeadHandler(head, "split"))
    good = np.zeros(head.feature_shape, np.uint8)

    async def body(port):
        ok = await connect_tcp("127.0.0.1", port, device_id="good", key=None)
        bad = await connect_tcp("127.0.0.1", port, device_id="bad", key=None)
        with pytest.raises((RemoteError, ConnectionClosed), match="shape"):
            await bad.request(Data(0, 1, FeatureMap(np.zeros((4, 5, 5), np.uint8), 1.0)),
                              timeout=5)
        for seq in range(5):
            await ok.request(Data(0, seq, FeatureMap(good, 1 / 255)), timeout=5)
        await ok.close()
        return server.metrics

    metrics = asyncio.run(_with_server(server, body))
    assert metrics.rejected == 1 and metrics.requests == 5
    assert server.sessions == {}  # closed sessions leave no state behind


def test_bad_server_settings_name_the_field(head):
    with pytest.raises(ValueError, match="mode = 'edge'"):
        HeadHandler(head, "edge")
    with pytest.raises(ValueError, match="max_batch = 0"):
        PolicyServer(HeadHandler(head, "split"), max_batch=0)
