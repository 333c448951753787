"""Server scalability at 10 Hz per client, split policy vs server-only (thesis Table 7.6).

One policy server process (`pinfactory serve`, dynamic batching, 1 torch thread) on loopback
and load from separate processes: each holds asyncio bridge connections, and every client sends
one DATA every 100 ms and awaits its ACTION (a late ACTION delays the client's next send; missed
ticks are not made up). Split clients send precomputed 4x11x11 uint8 feature maps (the device
already encoded); server-only clients send 84x84 RGBA frames, which the server preprocesses,
stacks and runs through the whole MiniConv + head. A trial runs ~10 s (2 s warm-up, 8 s
measured) and passes when p95 latency < 100 ms (timeouts count as 1 s) and the achieved rate is
>= 95% of the offered rate; a failed trial is repeated once (the machine is shared). The client
count is doubled until a trial fails, then bisected. Writes
``bench/results/split_scalability.json``, ``.md`` and ``.png``.

    .venv/bin/python -m bench.split_scalability [--max-delay-ms 3] [--max-batch 64]
        [--load-procs 2] [--cap 4096]                         # ~8 min
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import multiprocessing as mp
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection as Pipe
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, machine, table, write_result

PERIOD_S = 0.1
P95_BUDGET_MS = 100.0
MIN_RATE_FRACTION = 0.95
TIMEOUT_S = 1.0
WARMUP_S = 2.0
WINDOW_S = 8.0
CONNECT_BATCH = 64
MODES = ("split", "server-only")
CLOCK_TICK = 1.0 / os.sysconf("SC_CLK_TCK")


# --- the load process ------------------------------------------------------------------------


def payload(mode: str) -> Any:
    from bridge import FeatureMap, Frame, PixelFormat

    rng = np.random.default_rng(0)
    if mode == "split":
        return FeatureMap(rng.integers(0, 256, (4, 11, 11), np.uint8), 1.0 / 255.0)
    return Frame(rng.integers(0, 256, (84, 84, 4), np.uint8), PixelFormat.RGBA8)


@dataclass
class ClientRecord:
    latencies_ms: list[float] = field(default_factory=list)
    sent: int = 0
    timeouts: int = 0
    errors: int = 0


async def _client(conn: Any, body: Any, t_first: float, t_measure: float, t_end: float,
                  rec: ClientRecord) -> None:
    from bridge import ConnectionClosed, Data, RemoteError

    seq, t_next = 0, t_first
    while True:
        delay = t_next - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        t_send = time.monotonic()
        if t_send >= t_end:
            return
        seq += 1
        ok, failed = False, False
        try:
            await conn.request(Data(0, seq, body), timeout=TIMEOUT_S)
            ok = True
        except (TimeoutError, asyncio.TimeoutError):
            pass
        except (ConnectionClosed, RemoteError, OSError):
            failed = True
        t_recv = time.monotonic()
        if t_send >= t_measure:
            rec.sent += 1
            if ok:
                rec.latencies_ms.append((t_recv - t_send) * 1e3)
            elif failed:
                rec.errors += 1
            else:
                rec.timeouts += 1
        if failed:
            return
        t_next = max(t_next + PERIOD_S, t_recv)


async def _connect_all(port: int, n: int, tag: str) -> list[Any]:
    from bridge import connect_tcp

    conns: list[Any] = []
    for i in range(0, n, CONNECT_BATCH):
        batch = range(i, min(n, i + CONNECT_BATCH))
        conns += await asyncio.gather(*(connect_tcp("127.0.0.1", port, device_id=f"{tag}-{j}",
                                                    key=None, timeout=30.0) for j in batch))
    return conns


async def _trial(pipe: Pipe, port: int, mode: str, n: int, tag: str) -> dict[str, Any]:
    body = payload(mode)
    conns = await _connect_all(port, n, tag)
    pipe.send("connected")
    t_start = pipe.recv()  # a shared monotonic start time from the parent
    rng = np.random.default_rng(n)
    phases = rng.uniform(0, PERIOD_S, n)
    t_measure, t_end = t_start + WARMUP_S, t_start + WARMUP_S + WINDOW_S
    records = [ClientRecord() for _ in range(n)]
    cpu = asyncio.ensure_future(_cpu_between(t_measure, t_end))
    await asyncio.gather(*(_client(c, body, t_start + ph, t_measure, t_end, r)
                           for c, ph, r in zip(conns, phases, records, strict=True)))
    for i in range(0, n, CONNECT_BATCH):
        await asyncio.gather(*(c.close() for c in conns[i:i + CONNECT_BATCH]),
                             return_exceptions=True)
    return {"latencies_ms": [x for r in records for x in r.latencies_ms],
            "sent": sum(r.sent for r in records), "timeouts": sum(r.timeouts for r in records),
            "errors": sum(r.errors for r in records), "cpu_s": await cpu}


async def _cpu_between(t0: float, t1: float) -> float:
    """This process's CPU seconds between monotonic times t0 and t1."""
    await asyncio.sleep(max(0.0, t0 - time.monotonic()))
    cpu0 = time.process_time()
    await asyncio.sleep(max(0.0, t1 - time.monotonic()))
    return time.process_time() - cpu0


def load_worker(pipe: Pipe, index: int) -> None:
    """A long-lived load process: runs one trial per ("trial", port, mode, n) message."""
    while True:
        msg = pipe.recv()
        if msg[0] == "stop":
            return
        _, port, mode, n, trial_id = msg
        try:
            result = asyncio.run(_trial(pipe, port, mode, n, f"load{index}-t{trial_id}"))
        except Exception as exc:  # reported to the parent, which stops the run
            result = {"error": f"{type(exc).__name__}: {exc}"}
        pipe.send(result)


# --- the orchestrator ---------------------------------------------------------------------------


class LoadPool:
    """`n_procs` load processes running `worker(pipe, index)` (default: this module's
    `load_worker`); a trial's clients are split evenly between them."""

    def __init__(self, n_procs: int, worker: Any = None) -> None:
        ctx = mp.get_context("spawn")
        self.pipes: list[Pipe] = []
        self.procs = []
        for i in range(n_procs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=worker or load_worker, args=(child, i), daemon=True)
            proc.start()
            self.pipes.append(parent)
            self.procs.append(proc)
        self.trials = 0
        self.window = (0.0, 0.0)  # wall-clock bounds of the last trial's measured window

    def run(self, port: int, mode: str, n: int,
            server_pid: int | None) -> tuple[list[dict[str, Any]], float]:
        """Results of each load process and the server's CPU seconds in the window."""
        self.trials += 1
        shares = [n // len(self.pipes) + (i < n % len(self.pipes)) for i in range(len(self.pipes))]
        active = [(p, s) for p, s in zip(self.pipes, shares, strict=True) if s > 0]
        for p, s in active:
            p.send(("trial", port, mode, s, self.trials))
        for p, _ in active:
            if not p.poll(120):
                raise RuntimeError("load process did not connect its clients in 120 s")
            reply = p.recv()
            if reply != "connected":
                raise RuntimeError(f"load process failed: {reply.get('error', reply)}")
        t_start = time.monotonic() + 0.2
        for p, _ in active:
            p.send(t_start)
        time.sleep(max(0.0, t_start + WARMUP_S - time.monotonic()))
        cpu0, wall0 = _cpu_s(server_pid), time.time()
        time.sleep(max(0.0, t_start + WARMUP_S + WINDOW_S - time.monotonic()))
        server_cpu = _cpu_s(server_pid) - cpu0
        self.window = (wall0, time.time())
        results = []
        for p, _ in active:
            if not p.poll(WARMUP_S + WINDOW_S + 120):
                raise RuntimeError("load process did not finish its trial")
            results.append(p.recv())
        for r in results:
            if "error" in r:
                raise RuntimeError(f"load process failed: {r['error']}")
        return results, server_cpu

    def close(self) -> None:
        for p in self.pipes:
            p.send(("stop",))
        for proc in self.procs:
            proc.join(10)
            if proc.is_alive():
                proc.terminate()


def _cpu_s(pid: int | None) -> float:
    if pid is None:
        return float("nan")
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) * CLOCK_TICK
    except (OSError, ValueError, IndexError):
        return float("nan")


def _batches(metrics: Path, t0: float, t1: float) -> dict[str, float | None]:
    sizes, compute = [], []
    if metrics.exists():
        for line in metrics.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("type") == "batch" and t0 <= rec["t"] <= t1:
                sizes.append(rec["size"])
                compute.append(rec["compute_ms"])
    return {"batch_size_mean": float(np.mean(sizes)) if sizes else None,
            "batch_compute_ms_median": float(np.median(compute)) if compute else None}


def trial(pool: LoadPool, port: int, mode: str, n: int, server_pid: int | None,
          metrics: Path) -> dict[str, Any]:
    """One trial at `n` clients: p95, achieved rate, CPU of the server and load processes."""
    results, server_cpu = pool.run(port, mode, n, server_pid)
    lat = [x for r in results for x in r["latencies_ms"]]
    timeouts = sum(r["timeouts"] for r in results)
    errors = sum(r["errors"] for r in results)
    samples = np.array(lat + [TIMEOUT_S * 1e3] * (timeouts + errors))
    p95 = float(np.percentile(samples, 95)) if samples.size else float("inf")
    p50 = float(np.percentile(samples, 50)) if samples.size else float("inf")
    offered = n / PERIOD_S
    achieved = len(lat) / WINDOW_S
    ok = p95 < P95_BUDGET_MS and achieved >= MIN_RATE_FRACTION * offered
    return {"mode": mode, "clients": n, "p50_ms": p50, "p95_ms": p95,
            "offered_rps": offered, "achieved_rps": achieved, "timeouts": timeouts,
            "errors": errors, "pass": bool(ok),
            "server_cpu_frac": server_cpu / WINDOW_S,
            "load_cpu_frac": sum(r["cpu_s"] for r in results) / WINDOW_S,
            **_batches(metrics, *pool.window)}


def _report(t: dict[str, Any]) -> None:
    print(f"{t['mode']:11s} {t['clients']:5d} clients: p50 {t['p50_ms']:7.1f} ms  p95 "
          f"{t['p95_ms']:7.1f} ms  rate {t['achieved_rps']:7.0f}/{t['offered_rps']:.0f}/s  "
          f"server CPU {t['server_cpu_frac']:.2f}  load CPU {t['load_cpu_frac']:.2f}  "
          f"batch {t['batch_size_mean'] or 0:.1f}  {'pass' if t['pass'] else 'FAIL'}",
          flush=True)


def search(pool: LoadPool, port: int, mode: str, start: int, cap: int, server_pid: int | None,
           metrics: Path, trials: list[dict[str, Any]]) -> int:
    """Most clients that pass: doubling from `start`, then bisection to within ~5%."""
    def passes(n: int) -> bool:
        for attempt in range(2):
            t = trial(pool, port, mode, n, server_pid, metrics)
            t["attempt"] = attempt
            trials.append(t)
            _report(t)
            if t["pass"]:
                return True
        return False

    good, bad, n = 0, None, start
    while n <= cap:
        if not passes(n):
            bad = n
            break
        good, n = n, n * 2
    if bad is None:
        return good
    while bad - good > max(4, good // 20):
        mid = (good + bad) // 2
        if passes(mid):
            good = mid
        else:
            bad = mid
    return good


def measure(args: argparse.Namespace) -> tuple[dict[str, int], list[dict[str, Any]]]:
    from bench.split_latency import run_dir
    from trainer.hosts.emulation.loop import start_policy_server

    run = run_dir(84)
    best: dict[str, int] = {}
    trials: list[dict[str, Any]] = []
    pool = LoadPool(args.load_procs)
    try:
        for mode in args.modes:
            with tempfile.TemporaryDirectory() as tmp:
                metrics = Path(tmp) / "metrics.jsonl"
                extra = ["--max-batch", str(args.max_batch), "--max-delay-ms",
                         str(args.max_delay_ms), "--metrics", str(metrics)]
                with start_policy_server(run, mode, extra=extra) as server:
                    port, pid = server.port, server.pid
                    best[mode] = search(pool, port, mode, args.start, args.cap, pid, metrics,
                                        trials)
                    print(f"{mode}: {best[mode]} clients", flush=True)
    finally:
        pool.close()
    return best, trials


# --- output ---------------------------------------------------------------------------------


def plot(trials: list[dict[str, Any]], best: dict[str, int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for mode, marker in zip(MODES, ("o", "s"), strict=True):
        best_p95: dict[int, float] = {}  # the better attempt at each client count
        for t in trials:
            if t["mode"] == mode:
                best_p95[t["clients"]] = min(t["p95_ms"], best_p95.get(t["clients"], math.inf))
        pts = sorted(best_p95.items())
        if not pts:
            continue
        xs, ys = zip(*pts, strict=True)
        ax.plot(xs, np.minimum(ys, 1e3), marker, ls="-", label=f"{mode} (max {best.get(mode)})")
    ax.axhline(P95_BUDGET_MS, color="k", ls=":", label="p95 budget 100 ms")
    ax.set(xscale="log", yscale="log", xlabel="clients at 10 Hz each",
           ylabel="p95 decision latency (ms)", title="One policy server, 84x84 input")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(best: dict[str, int], trials: list[dict[str, Any]], setup: dict[str, Any]) -> str:
    ratio = (best["split"] / best["server-only"]
             if best.get("server-only") and "split" in best else None)
    main = table(["constraint", "server-only", "split", "split / server-only",
                  "thesis server-only", "thesis split"],
                 [["10 Hz per client, p95 < 100 ms", best.get("server-only", "-"),
                   best.get("split", "-"), f"{ratio:.1f}x" if ratio else "-", 12, 36]])
    detail = table(["mode", "clients", "attempt", "p50 ms", "p95 ms", "achieved/offered rps",
                    "timeouts", "server CPU", "load CPU", "mean batch", "batch ms", "result"],
                   [[t["mode"], t["clients"], t["attempt"], f"{t['p50_ms']:.1f}",
                     f"{t['p95_ms']:.1f}", f"{t['achieved_rps']:,.0f}/{t['offered_rps']:,.0f}",
                     t["timeouts"], f"{t['server_cpu_frac']:.2f}", f"{t['load_cpu_frac']:.2f}",
                     f"{t['batch_size_mean']:.1f}" if t["batch_size_mean"] else "-",
                     f"{t['batch_compute_ms_median']:.2f}"
                     if t["batch_compute_ms_median"] else "-",
                     "pass" if t["pass"] else "fail"] for t in trials])
    return "\n".join(["## Clients one server holds at 10 Hz with p95 < 100 ms", "", main, "",
                      f"Setup: {json.dumps(setup)}", "", "## Trials", "", detail, "",
                      f"Machine: {machine()}", ""])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--max-batch", type=int, default=64)
    p.add_argument("--max-delay-ms", type=float, default=3.0)
    p.add_argument("--load-procs", type=int, default=2)
    p.add_argument("--start", type=int, default=32, help="first client count")
    p.add_argument("--cap", type=int, default=4096, help="largest client count tried")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    args = p.parse_args(argv)
    t0 = time.monotonic()
    best, trials = measure(args)
    setup = {"period_s": PERIOD_S, "p95_budget_ms": P95_BUDGET_MS, "warmup_s": WARMUP_S,
             "window_s": WINDOW_S, "min_rate_fraction": MIN_RATE_FRACTION,
             "timeout_s": TIMEOUT_S, "max_batch": args.max_batch,
             "max_delay_ms": args.max_delay_ms, "load_procs": args.load_procs,
             "server_torch_threads": 1, "transport": "TCP loopback, no keys",
             "wall_s": round(time.monotonic() - t0)}
    write_result("split_scalability", {"setup": setup, "max_clients": best, "trials": trials})
    plot(trials, best, RESULTS / "split_scalability.png")
    md = markdown(best, trials, setup)
    (RESULTS / "split_scalability.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
