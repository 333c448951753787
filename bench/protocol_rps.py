"""Round trips per second of `pinfactory serve`, batching on and off, and of the bridge vs gRPC.

Default: the CLI server users run. A tiny training run (``pinfactory train --steps 256``, or
the one given by ``--run``) is served by two ``pinfactory serve`` processes started through
``trainer.library.serve.launcher``: one with the default batching (``--max-batch 64 --max-delay-ms
2``) and one with batching off (``--max-batch 1 --max-delay-ms 0``). Devices send the head's
feature map (4x11x11 uint8, 484 bytes) and wait for each action (one request in flight each),
1 and 128 of them at once, each on its own TCP connection, from a separate load process;
runs of both servers are interleaved. Reports medians over repeats of round trips/s, latency
p50/p95, server CPU time per round trip, and the batch sizes and queueing the server's own
metrics recorded in each window. Writes ``bench/results/protocol_rps.json`` and ``.png``.

    .venv/bin/python -m bench.protocol_rps [--run RUN] [--repeats 5] [--clients 1 128]

``--grpc`` instead compares the protocols alone: the bridge (``serve_tcp`` with a handler
that returns a constant) against gRPC (``grpc.aio``, unary and bidirectional streaming)
carrying the same bytes, 484 and 1936 bytes, 1 to 128 clients; it writes
``bench/results/protocol_rps_grpc.json`` and ``.png``. ``--profile`` compares an async with
a sync bridge handler, then runs that bridge under cProfile (server and load process, 32
clients, 484 bytes) and writes both to ``bench/results/protocol_rps.profile.txt``.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import io
import itertools
import json
import multiprocessing as mp
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import ExitStack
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
BATCHING = {"on": [], "off": ["--max-batch", "1", "--max-delay-ms", "0"]}
"""`pinfactory serve` flags of each server compared: the defaults, and batching off."""


# Payloads: gRPC carries the bridge's own DATA and ACTION payload bytes.


def feature_map(shape: tuple[int, ...]) -> FeatureMap:
    """A deterministic uint8 feature map of ``shape`` (C, H, W)."""
    rng = np.random.default_rng(int(np.prod(shape)))
    return FeatureMap(rng.integers(0, 256, tuple(shape), dtype=np.uint8), 1.0 / 64)


def grpc_request(shape: tuple[int, ...]) -> bytes:
    """The DATA payload the bridge would send for this feature map (header stripped)."""
    return bytes(encode(Data(0, 1, feature_map(shape)))[HEADER_SIZE:])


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
    """One device: a bridge connection sending DATA and awaiting each ACTION.

    ``check``: the first reply must be the constant handler's action (protocol runs).
    """

    def __init__(self, port: int, index: int, shape: tuple[int, ...], check: bool = True) -> None:
        self.port, self.index, self.body = port, index, feature_map(shape)
        self.check = check
        self.seq = 0

    async def open(self) -> None:
        self.conn = await connect_tcp(HOST, self.port, device_id=f"bench-{self.index}", key=None)
        self.seq += 1
        reply = await self.conn.request(Data(self.index, self.seq, self.body))
        assert reply.value == ACTION or not self.check

    async def call(self) -> None:
        self.seq += 1
        await self.conn.request(Data(self.index, self.seq, self.body))

    async def close(self) -> None:
        await self.conn.close()


class GrpcUnaryClient:
    """One device: its own gRPC channel making a unary call per decision."""

    def __init__(self, port: int, index: int, shape: tuple[int, ...], check: bool = True) -> None:
        self.target, self.request = f"{HOST}:{port}", grpc_request(shape)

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

    def __init__(self, port: int, index: int, shape: tuple[int, ...], check: bool = True) -> None:
        self.target, self.request = f"{HOST}:{port}", grpc_request(shape)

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
    clients = [make(spec["port"], i, spec["shape"], spec.get("check", True))
               for i in range(spec["clients"])]
    await open_all(clients)
    window = Window()
    loops = [asyncio.create_task(client_loop(c, window)) for c in clients]
    await asyncio.sleep(spec["warmup"])
    server_cpu0, load_cpu0 = cpu_seconds(spec["server_pid"]), time.process_time()
    window.measuring, t0, wall0 = True, time.perf_counter(), time.time()
    await asyncio.sleep(spec["window"])
    window.measuring, elapsed, wall1 = False, time.perf_counter() - t0, time.time()
    server_cpu = cpu_seconds(spec["server_pid"]) - server_cpu0
    load_cpu = time.process_time() - load_cpu0
    window.stop = True
    await asyncio.gather(*loops)
    await asyncio.gather(*(c.close() for c in clients))
    return {**summarize_window(window.latencies_ns, elapsed, server_cpu, load_cpu),
            "t_start": wall0, "t_end": wall1}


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
            spec = {"protocol": protocol, "port": port, "shape": SHAPES[nbytes], "clients": clients,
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
        load.pipe.send({"protocol": "bridge", "port": ports[kind], "shape": SHAPES[484],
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
    spec = {"protocol": "bridge", "port": port, "shape": SHAPES[484], "clients": 32,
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


# `pinfactory serve`, batching on and off.


def trained_run(args: argparse.Namespace, tmp: Path) -> Path:
    """``--run``, or a tiny training run made now with ``pinfactory train``."""
    if args.run:
        return Path(args.run)
    out = tmp / "run"
    print(f"training a {args.train_steps}-step run to serve ...", flush=True)
    subprocess.run([sys.executable, "-m", "device.command_line", "train", "--steps",
                    str(args.train_steps), "--n-envs", "2", "--no-progress", "--out", str(out)],
                   check=True, stdout=subprocess.DEVNULL)
    return out


def batch_stats(metrics: Path, t_start: float, t_end: float) -> dict[str, float | None]:
    """Mean batch size and median queueing of the batches the server ran in a window."""
    batches = [r for r in map(json.loads, metrics.read_text().splitlines())
               if r["type"] == "batch" and t_start <= r["t"] <= t_end]
    if not batches:
        return {"batch_size_mean": None, "queue_ms_p50": None}
    return {"batch_size_mean": statistics.fmean(b["size"] for b in batches),
            "queue_ms_p50": statistics.median(b["queue_ms"] for b in batches)}


def serve_all(args: argparse.Namespace) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every (repeat, clients, batching) measurement against the two CLI servers."""
    from trainer.library.serve.launcher import ServerProcess, serve_command

    runs = []
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        run = trained_run(args, Path(tmp))
        servers = {}
        for name, flags in BATCHING.items():
            metrics = Path(tmp) / f"metrics-{name}.jsonl"
            cmd = serve_command("heads", run, "--port", "0", "--metrics", str(metrics), *flags)
            server = stack.enter_context(ServerProcess(cmd, timeout_s=120,
                                                       name=f"pinfactory serve ({name})"))
            servers[name] = (server, metrics)
        shape = tuple(servers["on"][0].ready["feature_shape"])
        load = spawn(load_main, False)
        stack.callback(load.stop)
        for repeat, clients, batching in itertools.product(range(args.repeats), args.clients,
                                                           BATCHING):
            server, metrics = servers[batching]
            load.pipe.send({"protocol": "bridge", "port": server.port, "shape": shape,
                            "check": False, "clients": clients, "warmup": args.warmup,
                            "window": args.window, "server_pid": server.pid})
            result = load.pipe.recv()
            result |= batch_stats(metrics, result["t_start"], result["t_end"])
            runs.append({"repeat": repeat, "batching": batching, "clients": clients, **result})
            print(f"  batching {batching:3s} {clients:4d} clients: {result['rps']:9,.0f} rt/s, "
                  f"batch {result['batch_size_mean'] or 0:5.1f}", flush=True)
    config = {"run": str(args.run or f"pinfactory train --steps {args.train_steps}"),
              "feature_shape": list(shape), "payload_bytes": int(np.prod(shape)),
              "batching": {k: v or ["--max-batch", "64", "--max-delay-ms", "2"]
                           for k, v in BATCHING.items()}}
    return runs, config


def serve_summary(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Medians over repeats per (clients, batching), with on/off ratios."""
    metrics = ("rps", "p50_us", "p95_us", "server_cpu_us", "batch_size_mean", "queue_ms_p50")
    out = []
    for clients in sorted({r["clients"] for r in runs}):
        row: dict[str, Any] = {"clients": clients}
        for batching in BATCHING:
            group = [r for r in runs if r["clients"] == clients and r["batching"] == batching]
            row["repeats"] = len(group)
            for m in metrics:
                values = [r[m] for r in group if r[m] is not None]
                row[f"{batching}_{m}"] = statistics.median(values) if values else None
        row["on_over_off"] = row["on_rps"] / row["off_rps"]
        out.append(row)
    return out


def serve_table(rows: list[dict[str, Any]]) -> str:
    headers = ["clients", "batching on rt/s", "batching off rt/s", "on / off", "on p50 µs",
               "off p50 µs", "on p95 µs", "off p95 µs", "on server CPU µs/rt",
               "off server CPU µs/rt", "on mean batch", "on queue ms p50"]
    return table(headers, [
        [r["clients"], f"{r['on_rps']:,.0f}", f"{r['off_rps']:,.0f}", f"{r['on_over_off']:.2f}",
         r["on_p50_us"], r["off_p50_us"], r["on_p95_us"], r["off_p95_us"],
         r["on_server_cpu_us"], r["off_server_cpu_us"], f"{r['on_batch_size_mean']:.1f}",
         f"{r['on_queue_ms_p50']:.3f}"]
        for r in rows
    ])


def serve_plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(rows))
    for offset, batching in ((-0.2, "on"), (0.2, "off")):
        ax.bar(x + offset, [r[f"{batching}_rps"] for r in rows], 0.4,
               label=f"batching {batching}")
    ax.set_xticks(x, [f"{r['clients']} clients" for r in rows])
    ax.set_ylabel("round trips/s (median)")
    ax.set_title("pinfactory serve, trained head, loopback TCP")
    ax.legend()
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main_serve(args: argparse.Namespace) -> None:
    t0 = time.monotonic()
    runs, config = serve_all(args)
    rows = serve_summary(runs)
    print("\n" + serve_table(rows))
    for r in rows:
        print(f"{r['clients']} clients: batching on / off = {r['on_over_off']:.2f}")
    png = RESULTS / "protocol_rps.png"
    serve_plot(rows, png)
    config |= {"repeats": args.repeats, "window_s": args.window, "warmup_s": args.warmup,
               "clients": args.clients, "seconds": round(time.monotonic() - t0, 1)}
    path = write_result("protocol_rps", {"config": config, "summary": rows, "runs": runs})
    print(f"wrote {path} and {png} in {config['seconds']:.0f} s")


def main_grpc(args: argparse.Namespace) -> None:
    print(f"machine: {machine()}, grpcio {grpc.__version__}", flush=True)
    runs = run_all(args)
    summary = summarize(runs)
    by_config = ratios(summary)
    print("\n" + ratio_table(by_config) + "\n\n" + detail_table(summary))
    unary = [r["bridge_over_unary"] for r in by_config]
    print(f"\nbridge / gRPC unary: median {statistics.median(unary):.2f}x, "
          f"min {min(unary):.2f}x, max {max(unary):.2f}x")
    png = RESULTS / "protocol_rps_grpc.png"
    plot(summary, png)
    config = {"repeats": args.repeats, "window_s": args.window, "warmup_s": args.warmup,
              "clients": args.clients, "payload_shapes": {str(k): v for k, v in SHAPES.items()},
              "grpc": grpc.__version__}
    path = write_result("protocol_rps_grpc", {"config": config, "ratios": by_config,
                                              "summary": summary, "runs": runs})
    print(f"wrote {path} and {png}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="training run to serve (default: train a tiny one)")
    parser.add_argument("--train-steps", type=int, default=256,
                        help="steps of the run trained when --run is not given (default 256)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--window", type=float, default=2.0, help="seconds measured per run")
    parser.add_argument("--warmup", type=float, default=0.5, help="seconds before the window")
    parser.add_argument("--clients", type=int, nargs="+", default=None,
                        help="concurrent clients (default 1 128; --grpc: 1 8 32 128)")
    parser.add_argument("--grpc", action="store_true",
                        help="compare the bridge and gRPC protocols on a constant handler")
    parser.add_argument("--profile", action="store_true", help="profile the bridge instead")
    args = parser.parse_args()
    if args.profile:
        profile_bridge(args)
    elif args.grpc:
        args.clients = args.clients or [1, 8, 32, 128]
        main_grpc(args)
    else:
        args.clients = args.clients or [1, 128]
        main_serve(args)


if __name__ == "__main__":
    main()
