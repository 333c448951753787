"""Round trips per second of the bridge protocol vs gRPC (grpc.aio) on loopback.

Each request carries a uint8 feature map like the device sends (4x11x11 = 484 bytes and
16x11x11 = 1936 bytes); each reply is one discrete action. Clients run sequentially (one
request in flight each, like a real device), 1 to 128 of them at once, each on its own TCP
connection. Servers and clients live in separate processes: one server process per stack
(bridge, gRPC) and one load process per protocol (bridge, gRPC unary, gRPC bidirectional
streaming), all long-lived; runs are interleaved so that background load hits every protocol
alike. Reports medians over repeats of round trips/s in a fixed window after warm-up, latency
p50/p95 and CPU time per round trip on each side. Writes ``bench/results/protocol_rps.json``
and ``bench/results/protocol_rps.png``.

    .venv/bin/python -m bench.protocol_rps [--repeats 3] [--window 2] [--warmup 0.5]
        [--clients 1 8 32 128] [--profile]

``--profile`` instead compares an async with a sync bridge handler, then runs the bridge
under cProfile (server and load process, 32 clients, 484 bytes) and writes both to
``bench/results/protocol_rps.profile.txt``.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import io
import itertools
import multiprocessing as mp
import os
import pstats
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection as Pipe
from pathlib import Path
from typing import Any, Protocol

import grpc
import numpy as np

from bench.common import RESULTS, machine, table, write_result
from bridge import (
    Action,
    Data,
    FeatureMap,
    PacketType,
    connect_tcp,
    decode_payload,
    encode,
    serve_tcp,
)
from bridge.packets import HEADER_SIZE

HOST = "127.0.0.1"
SHAPES = {484: (4, 11, 11), 1936: (16, 11, 11)}
PROTOCOLS = ("bridge", "grpc-unary", "grpc-stream")
SERVER_OF = {"bridge": "bridge", "grpc-unary": "grpc", "grpc-stream": "grpc"}
UNARY = "/pinfactory.bench.Policy/Act"
STREAM = "/pinfactory.bench.Policy/ActStream"
ACTION = 1
GRPC_CHANNEL_OPTIONS = [("grpc.use_local_subchannel_pool", 1)]  # one TCP connection per client
CONNECT_BATCH = 32  # connections opened at once, below the listen backlog
CLOCK_TICK = 1.0 / os.sysconf("SC_CLK_TCK")
PROFILE_TXT = RESULTS / "protocol_rps.profile.txt"


# Payloads: gRPC carries the bridge's own DATA and ACTION payload bytes.


def feature_map(nbytes: int) -> FeatureMap:
    """A deterministic uint8 feature map of ``nbytes`` bytes."""
    rng = np.random.default_rng(nbytes)
    return FeatureMap(rng.integers(0, 256, SHAPES[nbytes], dtype=np.uint8), 1.0 / 64)


def grpc_request(nbytes: int) -> bytes:
    """The DATA payload the bridge would send for this feature map (header stripped)."""
    return bytes(encode(Data(0, 1, feature_map(nbytes)))[HEADER_SIZE:])


def grpc_reply() -> bytes:
    """The ACTION payload the bridge would send back (header stripped)."""
    now = time.monotonic_ns()
    return bytes(encode(Action(0, 1, ACTION, now, now, now))[HEADER_SIZE:])


def check_reply(payload: bytes) -> None:
    """Fail unless ``payload`` is an ACTION payload carrying the benchmark's action."""
    assert decode_payload(PacketType.ACTION, payload).value == ACTION


# Server processes.


async def _bridge_handler(session: object, data: Data) -> int:
    return ACTION


def _bridge_sync_handler(session: object, data: Data) -> int:
    return ACTION


async def _start_bridge(sync: bool = False) -> tuple[int, Callable[[], Any]]:
    handler = _bridge_sync_handler if sync else _bridge_handler
    server = await serve_tcp(HOST, 0, handler, keys=None)

    async def stop() -> None:
        server.close()
        await server.wait_closed()

    return server.port, stop


async def _start_grpc() -> tuple[int, Callable[[], Any]]:
    reply = grpc_reply()

    async def act(request: bytes, context: grpc.aio.ServicerContext) -> bytes:
        return reply

    async def act_stream(requests: object, context: grpc.aio.ServicerContext) -> None:
        while (await context.read()) is not grpc.aio.EOF:
            await context.write(reply)

    handler = grpc.method_handlers_generic_handler(
        "pinfactory.bench.Policy",
        {
            "Act": grpc.unary_unary_rpc_method_handler(act),
            "ActStream": grpc.stream_stream_rpc_method_handler(act_stream),
        },
    )
    server = grpc.aio.server()
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port(f"{HOST}:0")
    await server.start()
    return port, lambda: server.stop(grace=None)


async def _serve(kind: str, pipe: Pipe) -> None:
    starts = {"bridge": _start_bridge, "bridge-sync": lambda: _start_bridge(sync=True),
              "grpc": _start_grpc}
    port, stop = await starts[kind]()
    pipe.send(port)
    await asyncio.get_running_loop().run_in_executor(None, pipe.recv)
    await stop()


def server_main(pipe: Pipe, kind: str, profile: bool) -> None:
    """Server process: serve ``kind`` on a free port (sent back on ``pipe``) until told."""
    run_profiled(lambda: asyncio.run(_serve(kind, pipe)), profile, pipe)


# Clients, run by the load processes.


class Client(Protocol):
    async def open(self) -> None: ...
    async def call(self) -> None: ...
    async def close(self) -> None: ...


class BridgeClient:
    """One device: a bridge connection sending DATA and awaiting each ACTION."""

    def __init__(self, port: int, index: int, nbytes: int) -> None:
        self.port, self.index, self.body = port, index, feature_map(nbytes)
        self.seq = 0

    async def open(self) -> None:
        self.conn = await connect_tcp(HOST, self.port, device_id=f"bench-{self.index}", key=None)
        self.seq += 1
        reply = await self.conn.request(Data(self.index, self.seq, self.body))
        assert reply.value == ACTION

    async def call(self) -> None:
        self.seq += 1
        await self.conn.request(Data(self.index, self.seq, self.body))

    async def close(self) -> None:
        await self.conn.close()


class GrpcUnaryClient:
    """One device: its own gRPC channel making a unary call per decision."""

    def __init__(self, port: int, index: int, nbytes: int) -> None:
        self.target, self.request = f"{HOST}:{port}", grpc_request(nbytes)

    async def open(self) -> None:
        self.channel = grpc.aio.insecure_channel(self.target, options=GRPC_CHANNEL_OPTIONS)
        await self.channel.channel_ready()
        self.act = self.channel.unary_unary(
            UNARY, request_serializer=None, response_deserializer=None
        )
        check_reply(await self.act(self.request))

    async def call(self) -> None:
        await self.act(self.request)

    async def close(self) -> None:
        await self.channel.close()


class GrpcStreamClient:
    """One device: its own gRPC channel with one bidirectional stream, ping-pong."""

    def __init__(self, port: int, index: int, nbytes: int) -> None:
        self.target, self.request = f"{HOST}:{port}", grpc_request(nbytes)

    async def open(self) -> None:
        self.channel = grpc.aio.insecure_channel(self.target, options=GRPC_CHANNEL_OPTIONS)
        await self.channel.channel_ready()
        act = self.channel.stream_stream(
            STREAM, request_serializer=None, response_deserializer=None
        )
        self.stream = act()
        await self.stream.write(self.request)
        check_reply(await self.stream.read())

    async def call(self) -> None:
        await self.stream.write(self.request)
        await self.stream.read()

    async def close(self) -> None:
        await self.stream.done_writing()
        while (await self.stream.read()) is not grpc.aio.EOF:
            pass
        await self.channel.close()


CLIENTS: dict[str, type] = {
    "bridge": BridgeClient,
    "grpc-unary": GrpcUnaryClient,
    "grpc-stream": GrpcStreamClient,
}


@dataclass
class Window:
    """Shared by the client loops of one measurement."""

    measuring: bool = False
    stop: bool = False
    latencies_ns: list[int] = field(default_factory=list)


async def client_loop(client: Client, window: Window) -> None:
    """Sequential round trips until told to stop; records those finished in the window."""
    record = window.latencies_ns.append
    clock = time.perf_counter_ns
    while not window.stop:
        t0 = clock()
        await client.call()
        if window.measuring:
            record(clock() - t0)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK


async def open_all(clients: list[Client]) -> None:
    for start in range(0, len(clients), CONNECT_BATCH):
        await asyncio.gather(*(c.open() for c in clients[start : start + CONNECT_BATCH]))


async def measure(spec: dict[str, Any]) -> dict[str, Any]:
    """One measurement: open the clients, warm up, count round trips in the window."""
    make = CLIENTS[spec["protocol"]]
    clients = [make(spec["port"], i, spec["nbytes"]) for i in range(spec["clients"])]
    await open_all(clients)
    window = Window()
    loops = [asyncio.create_task(client_loop(c, window)) for c in clients]
    await asyncio.sleep(spec["warmup"])
    server_cpu0, load_cpu0 = cpu_seconds(spec["server_pid"]), time.process_time()
    window.measuring, t0 = True, time.perf_counter()
    await asyncio.sleep(spec["window"])
    window.measuring, elapsed = False, time.perf_counter() - t0
    server_cpu = cpu_seconds(spec["server_pid"]) - server_cpu0
    load_cpu = time.process_time() - load_cpu0
    window.stop = True
    await asyncio.gather(*loops)
    await asyncio.gather(*(c.close() for c in clients))
    return summarize_window(window.latencies_ns, elapsed, server_cpu, load_cpu)


def summarize_window(
    latencies_ns: list[int], elapsed: float, server_cpu: float, load_cpu: float
) -> dict[str, float]:
    n = len(latencies_ns)
    p50, p95 = np.percentile(np.asarray(latencies_ns, dtype=np.float64), [50, 95]) / 1e3
    return {
        "rps": n / elapsed,
        "p50_us": float(p50),
        "p95_us": float(p95),
        "server_cpu_us": server_cpu / n * 1e6,
        "load_cpu_us": load_cpu / n * 1e6,
        "round_trips": n,
        "seconds": elapsed,
    }


async def _load(pipe: Pipe) -> None:
    loop = asyncio.get_running_loop()
    while (spec := await loop.run_in_executor(None, pipe.recv)) is not None:
        pipe.send(await measure(spec))


def load_main(pipe: Pipe, profile: bool) -> None:
    """Load process: run each measurement spec received on ``pipe``, until None."""
    run_profiled(lambda: asyncio.run(_load(pipe)), profile, pipe)


def run_profiled(body: Callable[[], None], profile: bool, pipe: Pipe) -> None:
    """Run ``body``; under cProfile, send the top functions back on ``pipe`` afterwards."""
    if not profile:
        body()
        return
    profiler = cProfile.Profile()
    profiler.runcall(body)
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(25)
    pipe.send(out.getvalue())


# Orchestration.


@dataclass
class Worker:
    """A child process and the parent's end of its pipe."""

    process: mp.Process
    pipe: Pipe

    def stop(self) -> Any:
        """Tell the process to finish; returns its last message (a profile) if any."""
        self.pipe.send(None)
        try:
            last = self.pipe.recv() if self.pipe.poll(30) else None
        except EOFError:  # exited without a message
            last = None
        self.process.join(30)
        return last


def spawn(target: Callable[..., None], *args: object) -> Worker:
    """Start ``target(pipe, *args)`` in a fresh interpreter."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    process = ctx.Process(target=target, args=(child, *args), daemon=True)
    process.start()
    return Worker(process, parent)


def start_servers(profile: bool) -> dict[str, tuple[Worker, int]]:
    servers = {}
    for kind in ("bridge", "grpc"):
        worker = spawn(server_main, kind, profile)
        servers[kind] = (worker, worker.pipe.recv())
    return servers


def run_all(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every (repeat, protocol, payload, clients) measurement, interleaved."""
    servers = start_servers(profile=False)
    loads = {p: spawn(load_main, False) for p in PROTOCOLS}
    runs = []
    try:
        for repeat, nbytes, clients, protocol in itertools.product(
            range(args.repeats), SHAPES, args.clients, PROTOCOLS
        ):
            worker, port = servers[SERVER_OF[protocol]]
            spec = {"protocol": protocol, "port": port, "nbytes": nbytes, "clients": clients,
                    "warmup": args.warmup, "window": args.window,
                    "server_pid": worker.process.pid}
            loads[protocol].pipe.send(spec)
            result = loads[protocol].pipe.recv()
            runs.append({"repeat": repeat, "protocol": protocol, "payload_bytes": nbytes,
                         "clients": clients, **result})
            print(f"  {protocol:11s} {nbytes:5d} B {clients:4d} clients: "
                  f"{result['rps']:9,.0f} rt/s", flush=True)
    finally:
        for worker in [*loads.values(), *(w for w, _ in servers.values())]:
            worker.stop()
    return runs


def summarize(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Medians over repeats for each (payload, clients, protocol)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for run in runs:
        groups.setdefault((run["payload_bytes"], run["clients"], run["protocol"]), []).append(run)
    metrics = ("rps", "p50_us", "p95_us", "server_cpu_us", "load_cpu_us")
    return [
        {"payload_bytes": nbytes, "clients": clients, "protocol": protocol,
         "repeats": len(group),
         **{m: statistics.median(r[m] for r in group) for m in metrics}}
        for (nbytes, clients, protocol), group in sorted(groups.items())
    ]


def ratios(summary: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Bridge round trips/s over each gRPC mode's, per (payload, clients)."""
    rps = {(s["payload_bytes"], s["clients"], s["protocol"]): s["rps"] for s in summary}
    keys = sorted({(s["payload_bytes"], s["clients"]) for s in summary})
    return [
        {"payload_bytes": n, "clients": c, "bridge_rps": rps[n, c, "bridge"],
         "grpc_unary_rps": rps[n, c, "grpc-unary"], "grpc_stream_rps": rps[n, c, "grpc-stream"],
         "bridge_over_unary": rps[n, c, "bridge"] / rps[n, c, "grpc-unary"],
         "bridge_over_stream": rps[n, c, "bridge"] / rps[n, c, "grpc-stream"]}
        for n, c in keys
    ]


def detail_table(summary: list[dict[str, Any]]) -> str:
    headers = ["payload B", "clients", "protocol", "round trips/s", "p50 µs", "p95 µs",
               "server CPU µs/rt", "client CPU µs/rt"]
    rows = [[s["payload_bytes"], s["clients"], s["protocol"], f"{s['rps']:,.0f}",
             s["p50_us"], s["p95_us"], s["server_cpu_us"], s["load_cpu_us"]] for s in summary]
    return table(headers, rows)


def ratio_table(rows: list[dict[str, Any]]) -> str:
    headers = ["payload B", "clients", "bridge rt/s", "gRPC unary rt/s", "gRPC stream rt/s",
               "bridge / unary", "bridge / stream"]
    return table(headers, [
        [r["payload_bytes"], r["clients"], f"{r['bridge_rps']:,.0f}",
         f"{r['grpc_unary_rps']:,.0f}", f"{r['grpc_stream_rps']:,.0f}",
         f"{r['bridge_over_unary']:.2f}x", f"{r['bridge_over_stream']:.2f}x"]
        for r in rows
    ])


def plot(summary: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SHAPES), figsize=(10, 4), sharey=True)
    for ax, nbytes in zip(axes, SHAPES, strict=True):
        for protocol in PROTOCOLS:
            points = [(s["clients"], s["rps"]) for s in summary
                      if s["payload_bytes"] == nbytes and s["protocol"] == protocol]
            ax.plot(*zip(*points, strict=True), marker="o", label=protocol)
        ax.set_xscale("log", base=2)
        ticks = sorted({s["clients"] for s in summary})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.set_title(f"{nbytes} B feature map ({'x'.join(map(str, SHAPES[nbytes]))})")
        ax.set_xlabel("concurrent clients")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("round trips/s (median)")
    axes[0].legend()
    fig.suptitle("Loopback round trips/s: bridge vs gRPC (grpc.aio), one request in flight each")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def handler_comparison(args: argparse.Namespace, clients: int) -> str:
    """Bridge with an async vs a plain (sync) handler: the cost of a task per DATA."""
    servers = {kind: spawn(server_main, kind, False) for kind in ("bridge", "bridge-sync")}
    ports = {kind: worker.pipe.recv() for kind, worker in servers.items()}
    load = spawn(load_main, False)
    runs: dict[str, list[dict[str, float]]] = {kind: [] for kind in servers}
    for _, kind in itertools.product(range(args.repeats), servers):
        load.pipe.send({"protocol": "bridge", "port": ports[kind], "nbytes": 484,
                        "clients": clients, "warmup": args.warmup, "window": args.window,
                        "server_pid": servers[kind].process.pid})
        runs[kind].append(load.pipe.recv())
    for worker in (load, *servers.values()):
        worker.stop()
    lines = [f"bridge handler, 484 B, {clients} clients, median of {args.repeats}:"]
    for kind, results in runs.items():
        rps = statistics.median(r["rps"] for r in results)
        cpu = statistics.median(r["server_cpu_us"] for r in results)
        lines.append(f"  {kind:11s} {rps:9,.0f} round trips/s, server CPU {cpu:.1f} µs/rt")
    return "\n".join(lines)


def profile_bridge(args: argparse.Namespace) -> None:
    """Run one bridge measurement with both processes under cProfile; save the hot spots."""
    comparison = handler_comparison(args, clients=32)
    print(comparison, flush=True)
    server = spawn(server_main, "bridge", True)
    port = server.pipe.recv()
    load = spawn(load_main, True)
    spec = {"protocol": "bridge", "port": port, "nbytes": 484, "clients": 32,
            "warmup": args.warmup, "window": max(args.window, 3.0),
            "server_pid": server.process.pid}
    load.pipe.send(spec)
    result = load.pipe.recv()
    load_profile, server_profile = load.stop(), server.stop()
    text = (f"{comparison}\n\n"
            f"bridge, 484 B, 32 clients, under cProfile: {result['rps']:,.0f} round trips/s\n\n"
            f"== server process ==\n{server_profile}\n== load process ==\n{load_profile}")
    PROFILE_TXT.write_text(text)
    print(text)
    print(f"wrote {PROFILE_TXT}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--window", type=float, default=2.0, help="seconds measured per run")
    parser.add_argument("--warmup", type=float, default=0.5, help="seconds before the window")
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 8, 32, 128])
    parser.add_argument("--profile", action="store_true", help="profile the bridge instead")
    args = parser.parse_args()
    if args.profile:
        profile_bridge(args)
        return
    print(f"machine: {machine()}, grpcio {grpc.__version__}", flush=True)
    runs = run_all(args)
    summary = summarize(runs)
    by_config = ratios(summary)
    print("\n" + ratio_table(by_config) + "\n\n" + detail_table(summary))
    unary = [r["bridge_over_unary"] for r in by_config]
    print(f"\nbridge / gRPC unary: median {statistics.median(unary):.2f}x, "
          f"min {min(unary):.2f}x, max {max(unary):.2f}x")
    png = RESULTS / "protocol_rps.png"
    plot(summary, png)
    config = {"repeats": args.repeats, "window_s": args.window, "warmup_s": args.warmup,
              "clients": args.clients, "payload_shapes": {str(k): v for k, v in SHAPES.items()},
              "grpc": grpc.__version__}
    path = write_result("protocol_rps", {"config": config, "ratios": by_config,
                                         "summary": summary, "runs": runs})
    print(f"wrote {path} and {png}")


if __name__ == "__main__":
    main()
