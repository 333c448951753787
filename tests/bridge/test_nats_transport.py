"""The bridge over NATS: packets as message payloads through a real nats-server hub, NKey
authentication and subject permissions enforced by the hub, TLS, and the one-line errors."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

import numpy as np
import pytest

from bridge import AccessRefused, ConnectionClosed, Data, ErrorCode, RemoteError, Vector, encode
from bridge.nats_transport import (
    NatsConnection,
    NexusEndpoint,
    connect_nats,
    open_nats,
    queue_group,
    request_subject,
    serve_nats,
    serve_subject,
)
from bridge.packets import Hello, HelloStage

pytestmark = pytest.mark.skipif(
    shutil.which("nats-server") is None and not Path("/usr/sbin/nats-server").exists(),
    reason="nats-server (Debian package) is not installed")


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    from trainer.services.nexus.hub import Hub, HubConfig

    directory = tmp_path_factory.mktemp("hub")
    hub = Hub(HubConfig(dir=str(directory), port=0, cluster_port=0, monitor_port=0))
    hub.seeds = {"pi-01": hub.add_device("pi-01"), "pi-02": hub.add_device("pi-02"),
                 "desk": hub.add_server("desk", "default")}
    with hub:
        yield hub


def endpoint(hub, who: str, policy: str = "default") -> NexusEndpoint:
    return NexusEndpoint(tuple(hub.urls), policy, str(hub.seeds[who]), connect_timeout=3)


def double(session, data):
    return np.asarray(data.body.data) * 2


def test_request_reply_carries_the_bridge_packets_unchanged(hub):
    async def main():
        async with await serve_nats(endpoint(hub, "desk"), double):
            device = await connect_nats(endpoint(hub, "pi-01"), device_id="pi-01")
            # Then a second member of the queue group, which records the raw payloads it gets.
            raw = await open_nats(endpoint(hub, "desk"), name="tap")
            seen: list[bytes] = []

            async def tap(msg):
                seen.append(msg.data)

            try:
                await raw.subscribe(serve_subject("default"), queue=queue_group("default"),
                                    cb=tap)
                await raw.flush()

                async def ask(seq: int):
                    data = Data(0, seq, Vector([1.0, float(seq)]))
                    try:
                        return seq, (await device.request(data, timeout=1.0)).value
                    except TimeoutError:
                        return seq, None  # went to the tap, which does not answer

                answers = dict(await asyncio.gather(*(ask(seq) for seq in range(40))))
                await asyncio.sleep(0.1)
            finally:
                await device.close()
                await raw.close()
        return answers, seen

    answers, seen = asyncio.run(main())
    answered = {s: v for s, v in answers.items() if v is not None}
    assert answered and seen, "the queue group spread the requests over both members"
    assert len(answered) + len([p for p in seen if p[0] == 2]) == 40
    for seq, value in answered.items():
        assert list(value) == [2.0, 2.0 * seq]
    datas = [p for p in seen if p[0] == 2]
    seqs = {int.from_bytes(p[9:17], "big") for p in datas}
    for payload in datas:  # byte for byte the DATA packet, 5-byte header included
        seq = int.from_bytes(payload[9:17], "big")
        t_send = int.from_bytes(payload[17:25], "big")
        assert payload == encode(Data(0, seq, Vector([1.0, float(seq)]), t_send))
    assert seqs.isdisjoint(answered)


def test_a_wrong_nkey_is_refused_with_one_line(hub, tmp_path):
    from trainer.services.nexus.hub import new_seed

    stranger = tmp_path / "stranger.nk"
    stranger.write_text(new_seed()[0] + "\n")
    stranger.chmod(0o600)
    bad = NexusEndpoint(tuple(hub.urls), "default", str(stranger), connect_timeout=1)
    # AccessRefused, a ConnectionError: the device does not retry a refused NKey
    with pytest.raises(AccessRefused, match="refused the NKey of 'pi-01'.*[Aa]uthorization"):
        asyncio.run(connect_nats(bad, device_id="pi-01"))


def test_the_hubs_refusal_outranks_the_socket_reset_that_follows_it():
    from nats import errors

    from bridge.nats_transport import _failure_reason

    refusal = errors.Error("nats: 'Authorization Violation'")
    reset = ConnectionResetError(104, "Connection reset by peer")
    final = errors.NoServersError()
    assert _failure_reason([refusal, reset], final) == str(refusal)
    assert _failure_reason([reset, errors.TimeoutError()], final) == "nats: timeout"
    assert _failure_reason([], final) == str(final)


def test_a_device_may_publish_and_subscribe_only_on_its_own_subjects(hub):
    async def main():
        errors: list[str] = []

        async def on_error(exc):
            errors.append(str(exc))

        server = await open_nats(endpoint(hub, "desk"), name="server")
        got: list[str] = []

        async def record(msg):
            got.append(msg.subject)

        await server.subscribe(serve_subject("default"), queue=queue_group("default"),
                               cb=record)
        await server.flush()
        device = await open_nats(endpoint(hub, "pi-01"), name="pi-01", error_cb=on_error)
        await device.publish(request_subject("default", "pi-02"), b"\x04", reply="_INBOX.pi-01.x")
        await device.subscribe("_INBOX.pi-02.>")
        await device.publish(request_subject("default", "pi-01"), b"\x04", reply="_INBOX.pi-01.x")
        await device.flush()
        await asyncio.sleep(0.3)
        await device.close()
        await server.close()
        return errors, got

    errors, got = asyncio.run(main())
    errors = [e.lower() for e in errors]
    assert any("permissions violation for publish" in e and "pi-02" in e for e in errors), errors
    assert any("permissions violation for subscription" in e for e in errors), errors
    assert got == [request_subject("default", "pi-01")]  # only its own subject got through


def test_a_hello_naming_another_device_is_refused(hub):
    async def main():
        server = await serve_nats(endpoint(hub, "desk"), double)
        client = await open_nats(endpoint(hub, "pi-01"), name="pi-01",
                                 inbox="_INBOX.pi-01.default")
        conn = NatsConnection(client, request_subject("default", "pi-01"), client.new_inbox())
        await conn.start()
        try:
            await conn.send(Hello(HelloStage.CLIENT_HELLO, "pi-02"))
            return await asyncio.wait_for(conn.recv(), 3)
        finally:
            await conn.close()
            server.close()
            await server.wait_closed()

    reply = asyncio.run(main())
    assert reply.code == ErrorCode.AUTH_FAILED and "'pi-02' differs" in reply.message


def test_a_reply_to_somebody_elses_inbox_gets_no_answer(hub):
    async def main():
        server = await serve_nats(endpoint(hub, "desk"), double)
        client = await open_nats(endpoint(hub, "pi-01"), name="pi-01")
        await client.publish(request_subject("default", "pi-01"),
                             encode(Data(0, 1, Vector([1.0]))), reply="_INBOX.pi-02.abc")
        await client.flush()
        await asyncio.sleep(0.3)
        await client.close()
        server.close()
        await server.wait_closed()
        return server.dropped

    assert asyncio.run(main()) == 1


def test_no_server_for_the_policy_and_an_unreachable_hub_are_one_line_each(hub):
    with pytest.raises(ConnectionClosed, match="no policy server serves pinfactory.other.pi-01"):
        asyncio.run(connect_nats(endpoint(hub, "pi-01", "other"), device_id="pi-01"))
    from trainer.services.nexus.hub import free_port

    gone = NexusEndpoint((f"nats://127.0.0.1:{free_port()}",), "default",
                         str(hub.seeds["pi-01"]), connect_timeout=1)
    with pytest.raises(ConnectionError, match=r"hub nats://127.0.0.1:\d+ unreachable"):
        asyncio.run(connect_nats(gone, device_id="pi-01"))


def test_a_server_error_reaches_the_device_as_remote_error(hub):
    def picky(session, data):
        raise ValueError("stream 0 wants 3 values")

    async def main():
        from trainer.library.serve.handler import Handler
        from trainer.library.serve.policy_server import PolicyServer

        class Picky(Handler):
            def handle(self, session, data):
                return picky(session, data)

        policy = PolicyServer(Picky())
        server = await policy.listen("nexus", nexus=endpoint(hub, "desk"))
        device = await connect_nats(endpoint(hub, "pi-02"), device_id="pi-02")
        try:
            await device.request(Data(0, 1, Vector([1.0])), timeout=3)
        finally:
            await device.close()
            server.close()
            await server.wait_closed()

    with pytest.raises(RemoteError, match="MALFORMED: stream 0 wants 3 values"):
        asyncio.run(main())


def test_tls_hub_needs_its_ca(tmp_path):
    from trainer.services.nexus.hub import Hub, HubConfig

    hub = Hub(HubConfig(dir=str(tmp_path / "hub"), port=0, cluster_port=0, monitor_port=0,
                        tls=True))
    seeds = {"pi-01": hub.add_device("pi-01"), "desk": hub.add_server("desk", "default")}

    async def main():
        ca = str(hub.ca_file)
        server = await serve_nats(NexusEndpoint(tuple(hub.urls), "default", str(seeds["desk"]),
                                                ca), double)
        device = await connect_nats(NexusEndpoint(tuple(hub.urls), "default",
                                                  str(seeds["pi-01"]), ca), device_id="pi-01")
        value = (await device.request(Data(0, 1, Vector([3.0])), timeout=3)).value
        await device.close()
        server.close()
        await server.wait_closed()
        return value

    with hub:
        assert hub.urls[0].startswith("tls://")
        assert list(asyncio.run(main())) == [6.0]
        untrusted = NexusEndpoint(tuple(hub.urls), "default", str(seeds["pi-01"]),
                                  connect_timeout=2)
        with pytest.raises(ConnectionError, match="unreachable"):
            asyncio.run(connect_nats(untrusted, device_id="pi-01"))
