"""NEXUS hub limits (issue 27, findings 5 and 6): routes authenticated (TLS with the client
port's), no open monitoring endpoint, servers publishing only to their own policy's inboxes.

The route test runs a real nats-server as the intruder: a node that is not the hub's tries
to join node 0's route port without credentials and must not see a device's packets.
"""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import time

import pytest

from tests.trainer.nexus_support import NEEDS_NATS, endpoint, make_hub
from trainer.services.nexus.hub import (
    REDACTED,
    ROUTE_USER,
    Hub,
    HubConfig,
    free_port,
    nats_server_binary,
)

PORTS = [{"client": 4222 + i, "cluster": 6222 + i, "monitor": None} for i in range(3)]


def test_the_cluster_config_authenticates_routes_and_opens_no_monitor(tmp_path):
    pytest.importorskip("nkeys")
    hub = Hub(HubConfig(dir=str(tmp_path / "hub"), nodes=3))
    hub.add_server("desk", "default")
    conf = hub.node_config(1, PORTS)
    assert not {"http", "https", "http_port", "https_port", "monitor_port"} & set(conf)
    cluster = conf["cluster"]
    secret = cluster["authorization"]["password"]
    assert cluster["authorization"]["user"] == ROUTE_USER and len(secret) >= 32
    assert cluster["listen"] == "127.0.0.1:6223"
    assert cluster["routes"] == [f"nats-route://{ROUTE_USER}:{secret}@127.0.0.1:{p}"
                                 for p in (6222, 6224)]
    assert (tmp_path / "hub" / "route.secret").stat().st_mode & 0o777 == 0o600
    assert hub.node_config(0, PORTS)["cluster"]["authorization"]["password"] == secret
    shown = hub.node_config(0, PORTS, redact=True)["cluster"]
    assert secret not in str(shown) and shown["authorization"]["password"] == REDACTED
    # a server of policy P may publish only to the inboxes of devices talking to P
    (server,) = [u for u in conf["authorization"]["users"]
                 if "pinfactory.default.*" in str(u["permissions"]["subscribe"])]
    assert server["permissions"]["publish"] == {"allow": ["_INBOX.*.default.>"]}


def test_monitoring_is_opt_in_and_stays_on_loopback(tmp_path):
    pytest.importorskip("nkeys")
    hub = Hub(HubConfig(dir=str(tmp_path / "hub"), monitor=True, host="0.0.0.0"))
    conf = hub.node_config(0, [{"client": 4222, "cluster": None, "monitor": 8222}])
    assert conf["http"] == "127.0.0.1:8222"


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_with_tls_the_routes_run_tls_checked_against_the_hubs_ca(tmp_path):
    pytest.importorskip("nkeys")
    hub = Hub(HubConfig(dir=str(tmp_path / "hub"), nodes=2, tls=True))
    tls = hub.node_config(0, PORTS)["cluster"]["tls"]
    assert tls["ca_file"].endswith("tls/ca.pem") and tls["cert_file"].endswith("tls/hub.pem")


@NEEDS_NATS
def test_a_route_without_credentials_is_refused_by_a_real_nats_server(tmp_path):
    nats = pytest.importorskip("nats")
    hub = make_hub(tmp_path / "hub", nodes=2)
    with hub:
        monitors = [n["monitor"] for n in hub.ready_record()["nodes"]]
        route_port = hub.nodes[0]["cluster"]
        rogue_port = free_port()
        log = tmp_path / "rogue.log"
        rogue = subprocess.Popen(
            [nats_server_binary(), "-a", "127.0.0.1", "-p", str(rogue_port),
             "--cluster_name", "pinfactory-nexus", "--cluster", f"nats://127.0.0.1:{free_port()}",
             "--routes", f"nats-route://127.0.0.1:{route_port}", "-l", str(log)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 8
            hub_log = hub.dir / "logs" / "node-0.log"
            refused = False
            while time.monotonic() < deadline and not refused:
                time.sleep(0.1)
                text = hub_log.read_text(errors="replace")
                refused = "Router connection closed: Authentication Failure" in text

            async def eavesdrop() -> list[bytes]:
                seen: list[bytes] = []
                spy = await nats.connect(f"nats://127.0.0.1:{rogue_port}")

                async def record(msg) -> None:
                    seen.append(msg.data)

                await spy.subscribe(">", cb=record)
                await spy.flush()
                device = await nats.connect(hub.urls[0], nkeys_seed=str(hub.seeds["pi-01"]))
                for _ in range(5):
                    await device.publish("pinfactory.default.pi-01", b"observation")
                    await asyncio.sleep(0.1)
                await device.flush()
                await asyncio.sleep(0.5)
                await device.close()
                await spy.close()
                return seen

            seen = asyncio.run(eavesdrop())
        finally:
            rogue.terminate()
            rogue.wait(10)
    assert seen == [], "a route without credentials read a device's packets"
    assert refused, hub.log_tail(0, 20)
    assert monitors == [None, None]  # and no HTTP monitoring endpoint


@NEEDS_NATS
def test_a_server_may_not_publish_to_another_policys_inbox(tmp_path):
    pytest.importorskip("nats")
    from bridge.nats_transport import open_nats

    hub = make_hub(tmp_path / "hub")
    with hub:
        async def main() -> tuple[list[str], list[str]]:
            errors: list[str] = []

            async def on_error(exc: Exception) -> None:
                errors.append(str(exc).lower())

            device = await open_nats(endpoint(hub, "pi-01"), name="pi-01")
            got: list[str] = []

            async def record(msg) -> None:
                got.append(msg.subject)

            await device.subscribe("_INBOX.pi-01.>", cb=record)
            await device.flush()
            server = await open_nats(endpoint(hub, "desk"), name="server", error_cb=on_error)
            await server.publish("_INBOX.pi-01.other.x", b"\x04")  # another policy's session
            await server.publish("_INBOX.pi-01.default.x", b"\x04")  # its own policy's
            await server.flush()
            await asyncio.sleep(0.3)
            await server.close()
            await device.close()
            return errors, got

        errors, got = asyncio.run(main())
    assert got == ["_INBOX.pi-01.default.x"]
    assert any("permissions violation for publish" in e and "other" in e for e in errors)
