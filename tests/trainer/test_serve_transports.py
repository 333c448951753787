"""`pinfactory serve` and `PolicyServer.listen` pick the transport from the bridge registry:
a registered plug-in is a valid --transport and config value and is what listen uses; the old
--unix and --nexus spellings still pick theirs; an unknown name is one line."""

from __future__ import annotations

import argparse
import asyncio

import pytest

from bridge import Data, Endpoint, Vector, get_transport
from device.command_line import main
from tests.bridge.transport_support import PLUGIN, plugin_transport
from trainer.commands import serve as serve_command
from trainer.library.serve.handler import Handler
from trainer.library.serve.policy_server import PolicyServer


class Seven(Handler):
    kind = "seven"

    def handle(self, session, data):
        return 7


def _args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    serve_command.add_arguments(parser)
    args = parser.parse_args(argv)
    serve_command.resolve_config(args)
    serve_command.check_arguments(parser, args)
    return args


def test_a_plug_in_transport_is_a_valid_option_and_config_value_and_listen_uses_it(tmp_path):
    with plugin_transport() as calls:
        assert _args(["run", "--transport", PLUGIN]).transport == PLUGIN
        config = tmp_path / "serve.toml"
        config.write_text(f'target = "run"\ntransport = "{PLUGIN}"\n')
        assert _args(["--config", str(config)]).transport == PLUGIN

        async def body():
            server = PolicyServer(Seven())
            listener = await server.listen(PLUGIN, "127.0.0.1", 0)
            try:
                conn = await get_transport(PLUGIN).connect(
                    Endpoint("127.0.0.1", listener.port), device_id="d", key=None)
                try:
                    return (await conn.request(Data(0, 0, Vector([1.0])), timeout=5)).value
                finally:
                    await conn.close()
            finally:
                listener.close()
                await listener.wait_closed()

        assert asyncio.run(asyncio.wait_for(body(), 30)) == 7
    assert [c[0] for c in calls] == ["listen", "connect"]
    options = calls[0][3]  # the policy server's session hook on the transport's defaults
    assert options.on_session_closed is not None


def test_the_old_spellings_pick_their_transport():
    assert _args(["run"]).transport == "tcp"
    assert _args(["run", "--unix", "/tmp/s"]).transport == "unix"
    assert _args(["run", "--transport", "unix", "--unix", "/tmp/s"]).transport == "unix"
    assert _args(["run", "--transport", "udp"]).transport == "udp"


@pytest.mark.parametrize(("argv", "message"), [
    (["run", "--transport", "unix"], "--transport unix needs --unix"),
    (["run", "--transport", "nexus"], "--transport nexus needs --nexus"),
])
def test_a_transport_without_its_endpoint_is_one_line(argv, message, capsys):
    assert main(["serve", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_an_unknown_transport_is_one_line_naming_the_known_ones(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["serve", "run", "--transport", "sctp"])
    err = capsys.readouterr().err
    assert ("argument --transport: invalid choice: 'sctp' (choose from 'tcp', 'udp', 'unix', "
            "'nexus')") in err
    config = tmp_path / "serve.toml"
    config.write_text('target = "run"\ntransport = "sctp"\n')
    assert main(["serve", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "transport = 'sctp': expected one of 'tcp', 'udp', 'unix', " \
        "'nexus'" in err[0], err
    with pytest.raises(ValueError, match=r"^transport = 'sctp': must be one of tcp, udp, unix, "
                                         r"nexus$"):
        asyncio.run(PolicyServer(Seven()).listen("sctp"))
