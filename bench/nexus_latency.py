"""What the NEXUS hub adds to one decision: NATS request/reply vs direct TCP on loopback.

Two real `pinfactory serve` processes of the same split policy head (4x11x11 feature maps,
1 torch thread, batching as default) run side by side: one listens on TCP, the other serves
through a one-node hub (`nats-server` started here, NKey auth, no TLS). One client (this
process) sends one DATA at a time and awaits its ACTION; rounds alternate TCP and NATS so both
see the same machine load. Each round is 300 decisions after 30 of warm-up; the figures are the
medians over rounds of each round's p50 and p95. Target: NATS adds <= 0.5 ms p50.
Writes ``bench/results/nexus_latency.json`` and ``.md``.

    .venv/bin/python -m bench.nexus_latency [--rounds 7] [--requests 300]      # ~1.5 min
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, table, write_result

TARGET_ADDED_MS = 0.5
WARMUP = 30


async def _round(conn: Any, body: Any, n: int, seq0: int) -> list[float]:
    from bridge import Data

    samples = []
    for i in range(WARMUP + n):
        t0 = time.perf_counter()
        await conn.request(Data(0, seq0 + i, body), timeout=5.0)
        if i >= WARMUP:
            samples.append((time.perf_counter() - t0) * 1e3)
    return samples


async def measure(tcp_port: int, nexus: Any, device: str, rounds: int,
                  n: int) -> dict[str, list[dict[str, float]]]:
    from bench.split_scalability import payload
    from bridge import connect_tcp
    from bridge.nats_transport import connect_nats

    body = payload("split")
    tcp = await connect_tcp("127.0.0.1", tcp_port, device_id=device, key=None)
    nats = await connect_nats(nexus, device_id=device)
    out: dict[str, list[dict[str, float]]] = {"tcp": [], "nexus": []}
    try:
        for r in range(rounds):
            order = [("tcp", tcp), ("nexus", nats)] if r % 2 == 0 else [("nexus", nats),
                                                                          ("tcp", tcp)]
            for name, conn in order:
                s = await _round(conn, body, n, r * (n + WARMUP) * 2)
                out[name].append({"p50_ms": float(np.percentile(s, 50)),
                                  "p95_ms": float(np.percentile(s, 95))})
                print(f"round {r + 1}/{rounds} {name:5s}: p50 {out[name][-1]['p50_ms']:.3f} ms"
                      f"  p95 {out[name][-1]['p95_ms']:.3f} ms", flush=True)
    finally:
        await tcp.close()
        await nats.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--requests", type=int, default=300, help="measured decisions per round")
    args = p.parse_args(argv)

    from bench.split_latency import run_dir
    from bridge.nats_transport import NexusEndpoint
    from trainer.hosts.emulation.loop import start_policy_server
    from trainer.services.nexus.hub import Hub, HubConfig

    run = run_dir(84)
    with tempfile.TemporaryDirectory() as tmp:
        hub = Hub(HubConfig(dir=str(Path(tmp) / "hub"), port=0, cluster_port=0,
                            monitor_port=0))
        device = hub.add_device("bench-01")
        server_seed = hub.add_server("bench-server", "default")
        with hub:
            nexus_args = ["--nexus", hub.url, "--nexus-seed", str(server_seed)]
            with start_policy_server(run, "split") as tcp_server, \
                    start_policy_server(run, "split", extra=nexus_args):
                res = asyncio.run(measure(tcp_server.port, NexusEndpoint(
                    tuple(hub.urls), "default", str(device)), "bench-01", args.rounds,
                    args.requests))
    summary = {name: {k: statistics.median(r[k] for r in rounds) for k in ("p50_ms", "p95_ms")}
               for name, rounds in res.items()}
    added = summary["nexus"]["p50_ms"] - summary["tcp"]["p50_ms"]
    added_p95 = summary["nexus"]["p95_ms"] - summary["tcp"]["p95_ms"]
    rows = [["direct TCP", summary["tcp"]["p50_ms"], summary["tcp"]["p95_ms"]],
            ["NATS hub", summary["nexus"]["p50_ms"], summary["nexus"]["p95_ms"]],
            ["added by the hub", added, added_p95]]
    text = table(["path (loopback, split head)", "p50 ms", "p95 ms"],
                 [[r[0], f"{r[1]:.3f}", f"{r[2]:.3f}"] for r in rows])
    verdict = (f"NATS adds {added:.3f} ms p50 (target <= {TARGET_ADDED_MS} ms): "
               f"{'met' if added <= TARGET_ADDED_MS else 'NOT met'}")
    print(text)
    print(verdict)
    setup = {"rounds": args.rounds, "requests_per_round": args.requests, "warmup": WARMUP,
             "server": "pinfactory serve --handler heads --mode split (1 torch thread)",
             "hub": "nats-server, 1 node, NKey auth, no TLS", "command": " ".join(sys.argv)}
    write_result("nexus_latency", {"setup": setup, "rounds": res, "summary": summary,
                                   "added_p50_ms": added, "added_p95_ms": added_p95,
                                   "target_added_ms": TARGET_ADDED_MS,
                                   "met": added <= TARGET_ADDED_MS})
    (RESULTS / "nexus_latency.md").write_text(text + "\n\n" + verdict + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
