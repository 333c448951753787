"""The bundle claim of a CLIENT_HELLO (docs/protocol.md, "Bundle claim"): its bytes, and a
server's admission check refusing it with ERROR BUNDLE_REFUSED over TCP and UDP, in full once
the device has proven its key, and never more than it was sent before that."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import pytest

from bridge import (
    FINAL_CODES,
    BundleClaim,
    Data,
    Error,
    ErrorCode,
    ProtocolError,
    RemoteError,
    ServerOptions,
    Vector,
    connect_tcp,
    connect_udp,
    serve_tcp,
    serve_udp,
)
from bridge.udp import DEFAULT_UDP_OPTIONS
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, run

SERVED = BundleClaim("ab" * 32, "llvmpipe")
OTHER = BundleClaim("cd" * 32, "pi-zero-2w")


def test_a_claim_round_trips_and_padding_is_no_claim():
    token = SERVED.to_token()
    assert len(token) == 34 + len("llvmpipe") and token[0] == 1
    assert BundleClaim.from_token(token) == SERVED
    assert BundleClaim.from_token(token + bytes(5)) == SERVED  # later bytes are ignored
    for padding in (b"", bytes(32), b"\x02" + bytes(40)):  # empty, zeros, a later kind
        assert BundleClaim.from_token(padding) is None
    assert SERVED.short == "abababababab"


@pytest.mark.parametrize("token, message", [
    (b"\x01" + bytes(20), "at least 34 bytes, got 21"),
    (b"\x01" + bytes(32) + b"\x09abc", "profile ends at byte 43, past the token's 37"),
    (b"\x01" + bytes(32) + b"\x02\xff\xfe", "not valid UTF-8"),
])
def test_a_claim_cut_short_or_garbled_is_malformed(token, message):
    with pytest.raises(ProtocolError, match=message) as err:
        BundleClaim.from_token(token)
    assert err.value.code == ErrorCode.MALFORMED


def test_a_claim_refuses_what_is_not_a_sha256():
    with pytest.raises(ValueError, match="64 lowercase hex digits"):
        BundleClaim("AB" * 32)
    with pytest.raises(ValueError, match="profile length 300 exceeds 221"):
        BundleClaim("ab" * 32, "x" * 300)


seen: list = []


def admit_served(device_id, peer, bundle):
    seen.append((device_id, bundle))
    if bundle is None or bundle == SERVED:
        return None
    return Error(ErrorCode.BUNDLE_REFUSED, f"bundle refused: the device's encoder "
                 f"{bundle.short} ({bundle.profile} bundle) is not encoder {SERVED.short}, "
                 "which this server serves")


def echo(session, data):
    return data.body.data


def test_over_tcp_a_claim_is_checked_after_the_key_and_refused_in_one_final_error():
    seen.clear()

    async def scenario():
        options = ServerOptions(admit=admit_served)
        async with await serve_tcp("127.0.0.1", 0, echo, keys=KEYS, options=options) as srv:
            ok = await connect_tcp("127.0.0.1", srv.port, device_id=DEVICE, key=KEY,
                                   bundle=SERVED)
            value = (await ok.request(Data(0, 1, Vector([1.0])), timeout=5)).value
            (session,) = srv.sessions
            await ok.close()
            with pytest.raises(RemoteError) as refused:
                await connect_tcp("127.0.0.1", srv.port, device_id=DEVICE, key=KEY,
                                  bundle=OTHER)
            with pytest.raises(RemoteError) as wrong_key:  # no claim is checked before the key
                await connect_tcp("127.0.0.1", srv.port, device_id=DEVICE, key=bytes(32),
                                  bundle=OTHER)
            return list(value), session.bundle, refused.value, wrong_key.value

    value, bundle, refused, wrong_key = run(scenario())
    assert value == [1.0] and bundle == SERVED
    assert refused.code == ErrorCode.BUNDLE_REFUSED and refused.final
    assert "cdcdcdcdcdcd (pi-zero-2w bundle) is not encoder abababababab" in refused.message
    assert wrong_key.code == ErrorCode.AUTH_FAILED and wrong_key.final
    assert seen == [(DEVICE, SERVED), (DEVICE, OTHER)]
    assert FINAL_CODES == {ErrorCode.AUTH_FAILED, ErrorCode.UNSUPPORTED_VERSION,
                           ErrorCode.BUNDLE_REFUSED}


def test_over_udp_the_refusal_goes_in_full_once_the_key_is_proven():
    async def scenario():
        options = replace(DEFAULT_UDP_OPTIONS, admit=admit_served)
        keyed = await serve_udp("127.0.0.1", 0, echo, keys=KEYS, options=options)
        open_ = await serve_udp("127.0.0.1", 0, echo, keys=None, options=options)
        try:
            ok = await connect_udp("127.0.0.1", keyed.port, device_id=DEVICE, key=KEY,
                                   bundle=SERVED)
            await ok.close()
            errors = []
            for server, key in ((keyed, KEY), (open_, None)):
                with pytest.raises(RemoteError) as refused:
                    await connect_udp("127.0.0.1", server.port, device_id=DEVICE, key=key,
                                      bundle=OTHER, timeout=1.0, attempts=1)
                errors.append(refused.value)
            return errors
        finally:
            keyed.close()
            open_.close()

    proven, unproven = run(scenario())
    assert proven.code == ErrorCode.BUNDLE_REFUSED
    assert proven.message.endswith("which this server serves")
    # an open server has no proof of the address: no more bytes than the CLIENT_HELLO sent
    hello_size = 5 + 4 + len(DEVICE) + 1 + len(OTHER.to_token())
    assert unproven.code == ErrorCode.BUNDLE_REFUSED
    assert 7 + len(unproven.message.encode()) <= hello_size < 7 + len(proven.message.encode())


def test_a_garbled_claim_is_malformed_and_a_crashing_check_internal():
    def crash(device_id, peer, bundle):
        raise RuntimeError("boom")

    async def scenario():
        from bridge import Hello, HelloStage, encode
        from tests.bridge.bridge_support import RawPeer

        async with await serve_tcp("127.0.0.1", 0, echo, keys=None,
                                   options=ServerOptions(admit=crash)) as srv:
            def garbled():
                peer = RawPeer(("127.0.0.1", srv.port))
                peer.send(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE, b"\x01" + bytes(3))))
                return peer.recv_packet()

            bad = await asyncio.to_thread(garbled)
            with pytest.raises(RemoteError) as crashed:
                await connect_tcp("127.0.0.1", srv.port, device_id=DEVICE, key=None,
                                  bundle=SERVED)
            return bad, crashed.value

    bad, crashed = run(scenario())
    assert bad.code == ErrorCode.MALFORMED and "at least 34 bytes" in bad.message
    assert crashed.code == ErrorCode.INTERNAL and not crashed.final
