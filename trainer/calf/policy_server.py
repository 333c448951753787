"""``python -m trainer.calf.policy_server RUN_DIR``: serve one trained policy over the bridge.

Prints one JSON line ``{"host": ..., "port": ...}`` on stdout once it listens, then serves
until stdin closes (its parent went away) or it is terminated.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path


async def _serve(run_dir: Path, transport: str, tick_age: bool, host: str,
                 actions: str) -> None:
    from trainer.calf.envs import env_spec
    from trainer.calf.policy import PolicyRunner
    from trainer.calf.realtime import PolicyService, serve_policy
    from trainer.calf.training import load_config

    cfg = load_config(run_dir)
    spec = env_spec(cfg.env)
    runner = PolicyRunner(run_dir / "model.zip", spec, actions)
    service = PolicyService(runner, spec, tick_age=tick_age, **cfg.delivery())
    server = await serve_policy(service, transport, host)  # type: ignore[arg-type]
    host, port = server.address[:2]
    print(json.dumps({"host": host, "port": port}), flush=True)
    loop = asyncio.get_running_loop()
    # Serve until the parent closes our stdin.
    await loop.run_in_executor(None, sys.stdin.read)
    server.close()
    await server.wait_closed()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--transport", choices=("udp", "tcp"), default="udp")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--raw-age", action="store_true",
                   help="give the policy the continuous observation age, not whole periods")
    from trainer.calf.policy import ACTION_CHOICES

    p.add_argument("--actions", choices=ACTION_CHOICES, default=None,
                   help="how actions are picked (default: the environment's)")
    args = p.parse_args(argv)
    asyncio.run(_serve(args.run_dir, args.transport, not args.raw_age, args.host,
                       args.actions or ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
