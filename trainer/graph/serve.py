"""Host a graph config's units behind a bridge server, as a separate process.

``python -m trainer.graph.serve CONFIG --units a,b [--port 0]`` prints ``PORT <n>`` once it
listens and serves until its standard input closes (the parent went away) or SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys


async def _serve(args: argparse.Namespace) -> None:
    from trainer.graph.build import build_unit
    from trainer.graph.config import load_config
    from trainer.graph.remote import serve_units

    cfg = load_config(args.config)
    names = [n for n in args.units.split(",") if n]
    for name in names:
        if name not in cfg.spec.units:
            raise ValueError(f"--units: {name!r} is not a unit of {args.config}")
    units = {n: build_unit(cfg.spec.units[n], cfg.base_dir) for n in names}
    server = await serve_units(cfg.spec, units, args.host, args.port)
    print(f"PORT {server.port}", flush=True)
    loop = asyncio.get_running_loop()
    stop = loop.create_future()
    loop.add_signal_handler(signal.SIGTERM, lambda: stop.done() or stop.set_result(None))
    loop.add_reader(sys.stdin.fileno(), lambda: sys.stdin.buffer.read1(4096) or
                    (stop.done() or stop.set_result(None)))
    await stop
    server.close()
    await server.wait_closed()


def main(argv: list[str] | None = None) -> int:
    """Parse arguments and serve."""
    p = argparse.ArgumentParser(prog="python -m trainer.graph.serve", description=__doc__)
    p.add_argument("config")
    p.add_argument("--units", required=True, help="comma-separated unit names to host")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    asyncio.run(_serve(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
