"""`pinfactory serve TARGET`: the one policy server, for every kind of handler.

- ``--handler heads`` (default): TARGET is a training run; its policy head answers many
  devices in batches, in split mode (feature maps) or server-only mode (raw frames).
- ``--handler calf``: TARGET is a CALF training run; each session is one real-time
  environment, decided once a control period from its newest observation.
- ``--handler graph``: TARGET is a graph config; ``--units`` names the units it hosts for
  remote callers (DATA stream i goes to the unit at config position i).

Whatever the handler, the server prints one JSON line ``{"event": "ready", ...}`` on stdout
once it listens (see ``trainer.library.serve.launcher``), writes metrics as JSON lines with
``--metrics``, and stops on SIGTERM or Ctrl-C (with ``--until-eof`` also when stdin closes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bridge.transports import Transport, get_transport, transport_names
from device.schema import Bool, Float, Int, Key, Schema, Str, Table, flags_from_schema
from trainer.commands.options import (
    add_trust_pickle,
    non_negative_float,
    non_negative_int,
    port_number,
    positive_int,
)
from trainer.library.serve import HEAD_MODES

TRANSPORTS = transport_names()  # the registry's (bridge.transports), plug-ins included
#: The option that gives an endpoint beyond host and port, by ``Transport.reaches``. With
#: --transport left at tcp, giving it picks the transport of its name (``--unix PATH``: unix,
#: ``--nexus URL``: nexus), the spelling from before --transport named them.
ENDPOINT_FLAGS = {"path": "unix", "hub": "nexus"}
ACTION_CHOICES = ("", "greedy", "sampled")  # trainer.lab.calf.policy.ACTION_CHOICES and ""


def _run_kind(target: str) -> str | None:
    """What wrote the run directory ``target``: "train" (its train.json), "calf" (a CALF
    run's config.json without a train.json), or None."""
    from pathlib import Path

    d = Path(target)
    if (d / "train.json").is_file():
        return "train"
    return "calf" if (d / "config.json").is_file() else None


def _heads(args: argparse.Namespace):
    from trainer.library.serve.heads import HeadHandler, PolicyHead

    if _run_kind(args.target) == "calf":
        raise ValueError(f"{args.target}: a CALF run (`pinfactory calf train`), not a "
                         "`pinfactory train` run; serve it with --handler calf")
    return HeadHandler(PolicyHead.load(args.target, trust_pickle=args.trust_pickle), args.mode)


def _calf(args: argparse.Namespace):
    from pathlib import Path

    from trainer.lab.calf.realtime import TickedPolicy

    kind = _run_kind(args.target)
    if kind == "train":
        raise ValueError(f"{args.target}: a `pinfactory train` run, not a CALF run; serve it "
                         "with --handler heads (the default)")
    if kind is None:
        raise ValueError(f"{args.target}: not a CALF run (needs the config.json and "
                         "model.json + model.safetensors of `pinfactory calf train`)")
    return TickedPolicy.load(Path(args.target), tick_age=not args.raw_age,
                             actions=args.actions or "", trust_pickle=args.trust_pickle)


def _graph(args: argparse.Namespace):
    from trainer.library.graph.remote import UnitHandler

    return UnitHandler.load(args.target, [n for n in args.units.split(",") if n],
                            trust_pickle=args.trust_pickle)


#: ``--handler`` name -> the function that builds its ``Handler`` from the arguments.
HANDLERS = {"heads": _heads, "calf": _calf, "graph": _graph}
# Options that only one handler reads: given to another, they are a mistake.
HANDLER_ONLY = {"mode": "heads", "raw_age": "calf", "actions": "calf", "units": "graph"}

# `pinfactory serve --config FILE`: every option of the command as a key; a flag given
# overrides the file. The defaults here are the flags' defaults too.
SERVE_SCHEMA = Schema("serve", Table((
    Key("target", Str(min_len=1), doc="training run directory (heads, calf) or graph config "
        "(graph); the TARGET argument"),
    Key("handler", Str(choices=tuple(HANDLERS)), "heads", "what is served"),
    Key("transport", Str(choices=TRANSPORTS), "tcp",  # type: ignore[arg-type]
        "network transport; unix and nexus need `unix` and `nexus`, which also pick them"),
    Key("host", Str(min_len=1), "127.0.0.1", "address to listen on"),
    Key("port", Int(0, 65535), 7600, "port to listen on; 0 for any free one"),
    Key("unix", Str(), "", "listen on this Unix socket path instead of TCP/UDP"),
    Key("keys", Str(), "", "device key store (JSON/TOML); empty for an open server"),
    Key("tls_cert", Str(), "", "PEM certificate for TLS (tcp, unix)"),
    Key("tls_key", Str(), "", "PEM private key for TLS"),
    Key("metrics", Str(), "", "JSON-lines metrics file ('-' for stdout)"),
    Key("name", Str(), "", "the server's name in its metrics records and the host console; "
        "empty: the served run's directory name"),
    Key("max_batch", Int(1, 4096), 64, "largest batch; 1 turns batching off"),
    Key("max_delay_ms", Float(0.0, 1000.0), 2.0, "longest a forming batch waits for devices "
        "known to be sending; a lone request never waits"),
    Key("threads", Int(1, 256), 1, "torch threads"),
    Key("until_eof", Bool(), False, "also stop when standard input closes"),
    Key("mode", Str(choices=HEAD_MODES), "split", "heads: what devices send"),
    Key("raw_age", Bool(), False, "calf: the continuous observation age, not whole periods"),
    Key("actions", Str(choices=ACTION_CHOICES), "", "calf: how actions are picked; empty: "
        "the environment's"),
    Key("units", Str(), "", "graph: comma-separated unit names to host"),
    Key("nexus", Str(), "", "serve through the NEXUS hub at these nats:// or tls:// URLs "
        "(comma-separated) instead of listening; docs/nexus.md"),
    Key("nexus_seed", Str(), "", "nexus: this server's NKey seed file (`pinfactory nexus "
        "add-server`)"),
    Key("nexus_ca", Str(), "", "nexus: CA certificate the hub's TLS certificate is checked "
        "against"),
    Key("policy", Str(), "default", "nexus: the policy name; its servers share one queue "
        "group"),
    Key("max_unauthenticated", Int(0, 1_000_000), 0, "sessions connected but not yet "
        "authenticated (HELLO not completed), all sources together; at the cap the oldest of "
        "the busiest source is dropped; 0: 256, at most a quarter of the descriptor limit "
        "(RLIMIT_NOFILE)"),
    Key("max_unauthenticated_per_address", Int(1, 1_000_000), 16, "unauthenticated sessions "
        "one source address (IPv6: one /64) may hold; further connections from it are "
        "refused, with a warning at most every 10 s"),
    Key("insecure_permissions", Bool(), False, "use a key store or NKey seed that others may "
        "read (refused otherwise, like ssh; better: chmod 600 it)"),
    Key("trust_pickle", Bool(), False, "heads, calf, graph: load an SB3 model.zip (a pickle: "
        "it runs code when loaded) where a run has no model.json + model.safetensors; only "
        "for files you trust (docs/security.md)"),
), "Every key is also an option of `pinfactory serve` (`max_batch` is `--max-batch`, "
   "`target` the TARGET argument); an option given overrides the file."),
    "`pinfactory serve --config FILE`: the policy server.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", metavar="TARGET", nargs="?",
                   help="training run directory (heads, calf) or graph config (graph); "
                        "required here or as `target` in --config")
    p.add_argument("--config", help="TOML file with any of the options below (options given "
                                    "override it; keys: docs/config.md)")
    p.add_argument("--handler", choices=tuple(HANDLERS), default="heads",
                   help="what is served (default heads)")
    p.add_argument("--transport", choices=TRANSPORTS, default="tcp",
                   help="network transport: %(choices)s (default tcp; --unix PATH and "
                        "--nexus URL pick unix and nexus)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=port_number, default=7600,
                   help="port to listen on, 0 for any free one (default 7600)")
    p.add_argument("--unix", help="listen on this Unix socket path instead of TCP/UDP")
    p.add_argument("--keys", help="device key store (JSON/TOML); omit for an open server")
    p.add_argument("--tls-cert", help="PEM certificate for TLS (tcp, unix)")
    p.add_argument("--tls-key", help="PEM private key for TLS")
    p.add_argument("--metrics", help="JSON-lines metrics file ('-' for stdout); rotated at "
                   "10 MiB, 3 older files kept (FILE.1 ... FILE.3)")
    p.add_argument("--name", help="the server's name in its metrics records and the host "
                   "console (default: the served run's directory name)")
    p.add_argument("--max-batch", type=positive_int, default=64,
                   help="largest batch; 1 turns batching off (default 64)")
    p.add_argument("--max-delay-ms", type=non_negative_float, default=2.0,
                   help="longest a forming batch waits for devices known to be sending; a lone "
                        "request never waits (default 2 ms)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--until-eof", action="store_true",
                   help="also stop when standard input closes (for a parent process)")
    p.add_argument("--mode", default="split", choices=HEAD_MODES,
                   help="heads: what devices send (default split)")
    p.add_argument("--raw-age", action="store_true",
                   help="calf: give the policy the continuous observation age, not whole periods")
    p.add_argument("--actions", choices=ACTION_CHOICES[1:],
                   help="calf: how actions are picked, greedy or sampled (default: the "
                        "environment's)")
    p.add_argument("--units", help="graph: comma-separated unit names to host")
    p.add_argument("--nexus", metavar="URL", help="serve through the NEXUS hub at these "
                   "nats:// or tls:// URLs (comma-separated) instead of listening")
    p.add_argument("--nexus-seed", metavar="FILE",
                   help="nexus: this server's NKey seed file (pinfactory nexus add-server)")
    p.add_argument("--nexus-ca", metavar="FILE",
                   help="nexus: CA certificate to check the hub's TLS certificate against")
    p.add_argument("--policy", default="default",
                   help="nexus: the policy name; its servers share one queue group")
    p.add_argument("--max-unauthenticated", type=non_negative_int, default=0,
                   help="sessions connected but not yet authenticated, all sources together; "
                        "at the cap the oldest of the busiest source is dropped (default 0: "
                        "256, at most a quarter of the descriptor limit)")
    p.add_argument("--max-unauthenticated-per-address", type=positive_int, default=16,
                   help="unauthenticated sessions one source address may hold; more are "
                        "refused (default 16)")
    p.add_argument("--insecure-permissions", action="store_true",
                   help="use a --keys store or --nexus-seed that others may read (refused "
                        "otherwise, like ssh; better: chmod 600 it)")
    add_trust_pickle(p, "load an SB3 model.zip where a run has no model.json + "
                        "model.safetensors")
    flags_from_schema(p, SERVE_SCHEMA.table)


def resolve_config(args: argparse.Namespace) -> None:
    """Fill ``args`` from ``--config`` (checked by SERVE_SCHEMA), options given winning."""
    from device.schema import GIVEN, load_with_args

    if args.target is not None:
        setattr(args, GIVEN, {*getattr(args, GIVEN, ()), "target"})
    values = load_with_args(SERVE_SCHEMA.table, args.config, args, flags={"target": "TARGET"})
    vars(args).update(values)


def check_arguments(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """ValueError naming the option for a combination that cannot work."""
    for dest, owner in HANDLER_ONLY.items():
        if owner != args.handler and getattr(args, dest) != p.get_default(dest):
            flag = "--" + dest.replace("_", "-")
            raise ValueError(f"{flag}: applies to --handler {owner}, not {args.handler}")
    if args.handler == "graph" and not args.units:
        raise ValueError("--handler graph needs --units (comma-separated unit names)")
    transport = listen_transport(args)
    if args.unix and transport.reaches != "path" and not args.nexus:
        raise ValueError("--unix: a Unix socket is a stream transport, not --transport "
                         f"{transport.name}")
    if (args.tls_cert or args.tls_key) and not transport.tls and not args.nexus:
        raise ValueError("--tls-cert: TLS needs --transport tcp or --unix")
    if bool(args.tls_cert) != bool(args.tls_key):
        raise ValueError("--tls-cert and --tls-key go together")
    if args.nexus:
        from bridge.nats_transport import check_name, split_servers

        split_servers(args.nexus)
        check_name(args.policy, "--policy")
        if not args.nexus_seed:
            raise ValueError("--nexus needs --nexus-seed (the server's NKey seed file)")
        for flag in ("unix", "keys", "tls_cert"):
            if getattr(args, flag):
                raise ValueError(f"--{flag.replace('_', '-')}: not with --nexus (the hub "
                                 "authenticates devices; TLS is the hub URL's)")
        if transport.reaches != "hub":
            raise ValueError(f"--transport {transport.name}: not with --nexus (the hub "
                             "carries the packets)")
    elif args.nexus_seed or args.nexus_ca:
        raise ValueError("--nexus-seed and --nexus-ca apply to --nexus only")
    args.transport = transport.name


def listen_transport(args: argparse.Namespace) -> Transport:
    """The registry's transport that ``args`` listen on: ``--transport``, or the one
    ``--unix``/``--nexus`` names while it is tcp; ValueError when its endpoint is missing."""
    name = args.transport
    if name == "tcp":
        name = next((dest for dest in ENDPOINT_FLAGS.values() if getattr(args, dest)), name)
    transport = get_transport(name, "--transport")
    dest = ENDPOINT_FLAGS.get(transport.reaches)
    if dest is not None and not getattr(args, dest):
        raise ValueError(f"--transport {name} needs --{dest}")
    return transport


def build_handler(args: argparse.Namespace):
    """The ``Handler`` that ``args`` describes, built by its entry of ``HANDLERS``."""
    return HANDLERS[args.handler](args)


def run(args: argparse.Namespace) -> int:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    resolve_config(args)
    check_arguments(parser, args)

    import asyncio
    import contextlib
    import ssl
    import sys

    import torch

    from bridge import KeyStore
    from device.bounded import RotatingWriter
    from trainer.library.serve.policy_server import PolicyServer
    from trainer.library.serve.process import serve_until_stopped

    torch.set_num_threads(args.threads)
    handler = build_handler(args)
    keys = (KeyStore.load(args.keys, insecure_permissions=args.insecure_permissions)
            if args.keys else None)
    context = None
    if args.tls_cert:
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        context.load_cert_chain(args.tls_cert, args.tls_key)
    with contextlib.ExitStack() as stack:
        out = None
        if args.metrics == "-":
            out = sys.stdout
        elif args.metrics:
            out = stack.enter_context(RotatingWriter(args.metrics))  # 10 MiB x 3, rotated
        name = args.name or (Path(args.target).resolve().name if args.target else None)
        server = PolicyServer(handler, max_batch=args.max_batch, name=name,
                              max_delay_s=args.max_delay_ms / 1e3, metrics_out=out,
                              max_unauthenticated=args.max_unauthenticated or None,
                              max_unauthenticated_per_address=(
                                  args.max_unauthenticated_per_address))
        transport = args.transport  # resolved by check_arguments
        nexus = None
        if args.nexus:
            from bridge.nats_transport import NexusEndpoint

            nexus = NexusEndpoint(tuple(args.nexus.split(",")), args.policy, args.nexus_seed,
                                  args.nexus_ca or None,
                                  insecure_permissions=args.insecure_permissions)
        asyncio.run(serve_until_stopped(server, transport, args.host, args.port,
                                        path=args.unix, keys=keys, ssl_context=context,
                                        until_eof=args.until_eof, nexus=nexus))
    return 0
