"""The transport registry: every scheme is looked up by name, a registered plug-in is used
by connect and listen and shows in every live name list, an unknown name is one line."""

from __future__ import annotations

import argparse
import ssl

import numpy as np
import pytest

from bridge import (
    Data,
    Endpoint,
    Vector,
    get_transport,
    transport_names,
)
from bridge.nats_transport import DEFAULT_NATS_OPTIONS
from bridge.session import DEFAULT_OPTIONS
from bridge.transports import TRANSPORTS, Transport
from bridge.udp import DEFAULT_UDP_OPTIONS
from tests.bridge.bridge_support import run
from tests.bridge.transport_support import PLUGIN, plugin_transport


def test_the_built_in_schemes_and_what_each_reaches():
    assert list(TRANSPORTS) == ["tcp", "udp", "unix", "nexus"]
    assert {n: (t.reaches, t.tls, t.keys) for n, t in TRANSPORTS.items()} == {
        "tcp": ("host", True, True), "udp": ("host", False, True),
        "unix": ("path", True, True), "nexus": ("hub", False, False)}
    assert TRANSPORTS["tcp"].options == DEFAULT_OPTIONS
    assert TRANSPORTS["udp"].options == DEFAULT_UDP_OPTIONS
    assert TRANSPORTS["nexus"].options == DEFAULT_NATS_OPTIONS
    assert list(transport_names(tls=True)) == ["tcp", "unix"]
    assert list(transport_names(reaches=("host", "hub"))) == ["tcp", "udp", "nexus"]


def test_an_unknown_name_is_one_line_naming_the_field_the_value_and_the_known_names():
    with pytest.raises(ValueError) as info:
        get_transport("sctp", "[server] transport")
    assert str(info.value) == ("[server] transport = 'sctp': must be one of tcp, udp, unix, "
                               "nexus")
    with pytest.raises(ValueError, match=r"^--transport = 'unix': must be one of tcp, udp$"):
        get_transport("unix", "--transport", among=("tcp", "udp"))


def test_an_endpoint_a_transport_cannot_use_is_refused_before_any_io():
    context = ssl.create_default_context()
    with pytest.raises(ValueError, match=r"^transport = 'udp': TLS needs a stream transport "
                                         r"\(tcp, unix\)$"):
        get_transport("udp").check(Endpoint(ssl_context=context))
    with pytest.raises(ValueError, match="^transport = 'unix' needs a socket path$"):
        run(get_transport("unix").connect(Endpoint(), device_id="d", key=None))
    with pytest.raises(ValueError, match=r"^transport = 'nexus' needs the hub"):
        run(get_transport("nexus").listen(Endpoint(), lambda s, d: 0))
    with pytest.raises(ValueError, match="reaches = 'moon': must be one of host, path, hub"):
        Transport("x", TRANSPORTS["tcp"].client, TRANSPORTS["tcp"].server, reaches="moon")


def _vec(n: int) -> Vector:
    return Vector(np.full(2, n, dtype=np.float32))


def test_a_registered_plug_in_is_in_every_name_list_and_used_by_connect_and_listen():
    names = transport_names()
    parser = argparse.ArgumentParser()
    parser.add_argument("--transport", choices=names, default="tcp")  # built before it exists
    assert PLUGIN not in names
    with plugin_transport() as calls:
        assert list(names) == ["tcp", "udp", "unix", "nexus", PLUGIN]
        assert PLUGIN in transport_names(reaches=("host",), tls=False)
        assert parser.parse_args(["--transport", PLUGIN]).transport == PLUGIN
        scheme = get_transport(PLUGIN)

        async def body():
            server = await scheme.listen(Endpoint("127.0.0.1", 0), lambda s, d: 7)
            try:
                conn = await scheme.connect(Endpoint("127.0.0.1", server.port),
                                            device_id="pi-01", key=None)
                try:
                    return (await conn.request(Data(0, 0, _vec(1)), timeout=5)).value, \
                        server.port
                finally:
                    await conn.close()
            finally:
                server.close()
                await server.wait_closed()

        value, port = run(body())
        assert value == 7
        assert calls == [("listen", "127.0.0.1", 0, DEFAULT_OPTIONS),
                         ("connect", "127.0.0.1", port, "pi-01")]
    assert PLUGIN not in names
