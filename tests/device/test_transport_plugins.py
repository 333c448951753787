"""`device run`'s transport and sink, by name from their registries: a registered plug-in is
a valid [server] transport / [actuator] type and is what the run loop uses; an unknown name
is refused in one line."""

from __future__ import annotations

import asyncio

import pytest

from bridge import Data, Endpoint, Vector, get_transport, serve_udp
from device import actuate
from device.actuate import ActionSink, register_sink
from device.config import DeviceConfig, load_device_config
from device.run_command import build_runtime, server_connector
from device.schema import ConfigError
from tests.bridge.transport_support import PLUGIN, plugin_transport
from tests.device.run_support import emulated_device_toml

RECEIVED: list = []


class _Recorder(ActionSink):
    """The plug-in sink: keeps every action."""

    name = "recorder"

    def __init__(self, cfg) -> None:
        RECEIVED.clear()

    def send(self, action) -> None:
        RECEIVED.append(int(action))


def _config(tmp_path, server: str, actuator: str = '[actuator]\ntype = "log"\n'):
    path = emulated_device_toml(tmp_path, 7600, actuator, decisions=3)
    path.write_text(path.read_text().replace("[server]\nport = 7600\n", f"[server]\n{server}"))
    return load_device_config(path)


def test_a_plug_in_transport_and_sink_are_valid_config_and_run_the_loop(tmp_path, monkeypatch):
    monkeypatch.setattr(actuate, "SINKS", dict(actuate.SINKS))
    register_sink("recorder", "tests.device.test_transport_plugins:_Recorder")
    with plugin_transport() as calls:
        async def run():
            server = await get_transport(PLUGIN).listen(Endpoint("127.0.0.1", 0),
                                                        lambda s, d: 1)
            port = server.port
            cfg = _config(tmp_path, f'transport = "{PLUGIN}"\nport = {port}\n'
                                    'device_id = "pi-07"\n', '[actuator]\ntype = "recorder"\n')
            runtime = build_runtime(cfg)
            try:
                await runtime.connect_first(timeout=5.0)
                await runtime.run(decisions=3)
            finally:
                await runtime.close()
                runtime.source.close()
                server.close()
                await server.wait_closed()
            return runtime, port

        runtime, port = asyncio.run(asyncio.wait_for(run(), 30))
    assert runtime.stats.decisions == 3 and runtime.stats.actions == 3
    assert isinstance(runtime.sink, _Recorder) and RECEIVED == [1, 1, 1]
    assert ("connect", "127.0.0.1", port, "pi-07") in calls


def test_an_unknown_transport_or_sink_is_one_line(tmp_path):
    for server, where in (('transport = "sctp"\n', "[server] transport = 'sctp'"),
                          ('transport = "unix"\n', "[server] transport = 'unix'")):
        with pytest.raises(ConfigError) as info:
            _config(tmp_path, server)
        assert str(info.value).count("\n") == 0 and where in str(info.value)
        assert "'tcp', 'udp', 'nexus'" in str(info.value)
    with pytest.raises(ConfigError, match=r"\[actuator\] type = 'serial': expected one of "
                                          r"'hid', 'can', 'log'$"):
        _config(tmp_path, "", '[actuator]\ntype = "serial"\n')
    cfg = DeviceConfig()
    cfg.server.transport = "sctp"  # built in code: refused where it is used
    with pytest.raises(ValueError, match=r"^\[server\] transport = 'sctp': must be one of "
                                         r"tcp, udp, nexus$"):
        server_connector(cfg)


def test_udp_is_a_device_transport_and_refuses_tls(tmp_path):
    with pytest.raises(ValueError, match=r"\[server\] tls = true: transport = 'udp' carries "
                                         r"no TLS \(TLS: tcp\)"):
        _config(tmp_path, 'transport = "udp"\ntls = true\n')

    async def run():
        server = await serve_udp("127.0.0.1", 0, lambda s, d: 5, keys=None)
        try:
            cfg = _config(tmp_path, f'transport = "udp"\nport = {server.port}\n')
            conn = await server_connector(cfg)()
            try:
                return (await conn.request(Data(0, 0, Vector([1.0])), timeout=5)).value
            finally:
                await conn.close()
        finally:
            server.close()
            await server.wait_closed()

    assert asyncio.run(asyncio.wait_for(run(), 30)) == 5
