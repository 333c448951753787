"""`pinfactory nexus`: the NEXUS hub that devices and policy servers meet on (docs/nexus.md).

    pinfactory nexus add-device pi-01 --config hub.toml     # writes DIR/seeds/pi-01.nk
    pinfactory nexus add-server desk --policy default --config hub.toml
    pinfactory nexus start --config hub.toml                # one JSON ready line, then serves

``start`` writes each node's nats-server config from the registered users (NKeys and their
subject permissions), starts the nodes (``nodes`` of them, a cluster on this machine), prints
``{"event": "ready", "url": ..., ...}`` once every node answers and the routes are up, and
stops them on SIGTERM, Ctrl-C or (``--until-eof``) the end of standard input.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="nexus_command", required=True)
    start = sub.add_parser("start", help="start the hub's nats-server nodes and serve until "
                                         "stopped")
    device = sub.add_parser("add-device", help="register a device: a new NKey seed and its "
                                               "subject permissions")
    device.add_argument("name", metavar="NAME", help="the device's id (its [server] device_id)")
    server = sub.add_parser("add-server", help="register a policy server of one policy")
    server.add_argument("name", metavar="NAME", help="a name for the server's user")
    server.add_argument("--policy", default="default",
                        help="the policy it serves (its queue group)")
    show = sub.add_parser("show", help="print the users and the node config the hub would use")
    for q in (start, device, server, show):
        q.add_argument("--config", help="hub.toml with a [hub] table (keys: docs/nexus.md); "
                                        "default: a hub in ./nexus on 127.0.0.1:4222")
    for q in (device, server):
        q.add_argument("--force", action="store_true", help="replace the user's key")
    start.add_argument("--until-eof", action="store_true",
                       help="also stop when standard input closes (for a parent process)")
    start.add_argument("--timeout", type=float, default=15.0,
                       help="seconds the nodes have to become ready")


def _wait_for_stop(until_eof: bool) -> None:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if until_eof:
        def read() -> None:
            while sys.stdin.buffer.read1(4096):
                pass
            stop.set()

        threading.Thread(target=read, daemon=True).start()
    while not stop.wait(0.5):
        pass


def run(args: argparse.Namespace) -> int:
    from trainer.services.nexus.hub import Hub, load_hub_config

    hub = Hub(load_hub_config(args.config))
    if args.nexus_command == "add-device":
        path = hub.add_device(args.name, force=args.force)
        ca = f"; with {hub.ca_file} as hub_ca_file" if hub.ca_file else ""
        print(f"wrote {path} (device {args.name!r}: its [server] hub_seed_file{ca}; keep it "
              f"private)")
        return 0
    if args.nexus_command == "add-server":
        path = hub.add_server(args.name, args.policy, force=args.force)
        print(f"wrote {path} (policy server {args.name!r} of policy {args.policy!r}: "
              f"pinfactory serve ... --nexus URL --nexus-seed {path}; keep it private)")
        return 0
    if args.nexus_command == "show":
        ports = [{"client": 0, "cluster": 0, "monitor": 0}] * hub.config.nodes
        print(json.dumps({"users": hub.registry.users(),
                          "node-0": hub.node_config(0, ports, redact=True)}, indent=2))
        return 0
    if not hub.registry.devices:
        print("note: no device is registered yet (pinfactory nexus add-device NAME)",
              file=sys.stderr)
    hub.start(args.timeout)
    try:
        print(json.dumps(hub.ready_record()), flush=True)
        _wait_for_stop(args.until_eof)
    finally:
        hub.stop()
    print(f"stopped the hub ({len(hub.nodes)} node(s))", file=sys.stderr)
    return 0
