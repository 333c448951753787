"""`pinfactory serve RUN`: the policy server for many devices (split or server-only mode)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="training run directory (model.zip, train.json, encoder.json)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7600)
    p.add_argument("--unix", help="listen on this Unix socket path instead of TCP")
    p.add_argument("--mode", default="split", choices=("split", "server-only"))
    p.add_argument("--max-batch", type=int, default=64, help="largest batch (default 64)")
    p.add_argument("--max-delay-ms", type=float, default=2.0,
                   help="longest a request waits for a batch to fill (default 2 ms)")
    p.add_argument("--keys", help="device key store (JSON/TOML); omit for an open server")
    p.add_argument("--tls-cert", help="PEM certificate for TLS")
    p.add_argument("--tls-key", help="PEM private key for TLS")
    p.add_argument("--metrics", help="JSON-lines metrics file ('-' for stdout)")
    p.add_argument("--ready-file", help="write the listening port here once serving")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")


def run(args: argparse.Namespace) -> int:
    import asyncio
    import contextlib
    import ssl
    import sys
    from pathlib import Path

    import torch

    from bridge import KeyStore, ServerOptions, serve_tcp, serve_unix
    from trainer.serve.heads import PolicyHead
    from trainer.serve.server import PolicyServer

    torch.set_num_threads(args.threads)
    head = PolicyHead.load(args.run)
    keys = KeyStore.load(args.keys) if args.keys else None
    context = None
    if args.tls_cert:
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        context.load_cert_chain(args.tls_cert, args.tls_key)
    with contextlib.ExitStack() as stack:
        out = None
        if args.metrics == "-":
            out = sys.stdout
        elif args.metrics:
            out = stack.enter_context(open(args.metrics, "a"))
        server = PolicyServer(head, args.mode, args.max_batch, args.max_delay_ms / 1e3, out)

        async def main() -> None:
            options = ServerOptions(on_session_closed=server.forget)
            if args.unix:
                srv = await serve_unix(args.unix, server.handle, keys=keys, options=options,
                                       ssl_context=context)
                where = args.unix
            else:
                srv = await serve_tcp(args.host, args.port, server.handle, keys=keys,
                                      options=options, ssl_context=context)
                where = f"{args.host}:{srv.port}"
            print(f"serving {args.mode} policy {args.run} on {where} "
                  f"(features {head.feature_shape}, max batch {args.max_batch})", flush=True)
            if args.ready_file:
                Path(args.ready_file).write_text(str(srv.port if not args.unix else 0))
            async with srv:
                await asyncio.Event().wait()

        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(main())
    return 0
