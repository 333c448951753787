"""Scale-out through the NEXUS hub: clients at 10 Hz with p95 < 100 ms vs server processes.

The load and the pass rule are those of ``bench.split_scalability`` (split feature maps,
one DATA per client every 100 ms, p95 < 100 ms with timeouts counted as 1 s, >= 95% of the
offered rate), with shorter trials (1 s warm-up, 4 s measured). Three configurations run
side by side, all servers started at once, and are tried in turn at each step of one ladder
of client counts (100, 150, 200, 250, 300, 400, ...), the order rotating, so that all see the
same (shared, noisy) machine:

- ``tcp x1``: one `pinfactory serve` on TCP, clients connect directly (the baseline);
- ``nexus x1``: one server of policy "one" through a one-node hub (`nats-server`), every
  client its own NATS connection with its own NKey;
- ``nexus x2``: two server processes in policy "two"'s queue group; the devices do not change.

A failed trial is repeated once; a configuration that fails twice stops climbing. The
climb is made ``--repeats`` times (default 3) and the figure is the median. Each trial
reports the load processes' own CPU (cores over the measured window) and the servers' and
the hub's CPU (cores over the whole trial), since load, servers and hub share the machine.
Writes ``bench/results/nexus_scaleout.json`` and ``.md``.

    .venv/bin/python -m bench.nexus_scaleout [--cap 1000] [--repeats 3]      # ~6-10 min
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection as Pipe
from pathlib import Path
from typing import Any

import numpy as np

import bench.split_scalability as scal
from bench.common import RESULTS, table, write_result

WARMUP_S = 1.0
WINDOW_S = 4.0
CONFIGS = (("tcp", 1), ("nexus", 1), ("nexus", 2))
POLICIES = {1: "one", 2: "two"}
"""The policy (queue group) of the configuration with that many server processes."""
MATCH_FRACTION = 0.2


def _short_trials() -> None:
    scal.WARMUP_S, scal.WINDOW_S = WARMUP_S, WINDOW_S


async def _connect(target: tuple, n: int, index: int) -> list[Any]:
    from bridge import connect_tcp
    from bridge.nats_transport import NexusEndpoint, connect_nats

    conns: list[Any] = []
    for i in range(0, n, scal.CONNECT_BATCH):
        batch = range(i, min(n, i + scal.CONNECT_BATCH))
        if target[0] == "tcp":
            conns += await asyncio.gather(*(connect_tcp(
                "127.0.0.1", target[1], device_id=f"load{index}-{j}", key=None, timeout=30.0)
                for j in batch))
        else:
            _, url, seeds, policy = target
            conns += await asyncio.gather(*(connect_nats(NexusEndpoint(
                tuple(url.split(",")), policy, f"{seeds}/load{index}-{j}.nk",
                connect_timeout=30), device_id=f"load{index}-{j}", timeout=30.0)
                for j in batch))
    return conns


async def _load_trial(pipe: Pipe, target: tuple, n: int, index: int) -> dict[str, Any]:
    body = scal.payload("split")
    conns = await _connect(target, n, index)
    pipe.send("connected")
    t_start = pipe.recv()
    phases = np.random.default_rng(n).uniform(0, scal.PERIOD_S, n)
    t_measure, t_end = t_start + WARMUP_S, t_start + WARMUP_S + WINDOW_S
    records = [scal.ClientRecord() for _ in range(n)]
    cpu = asyncio.ensure_future(scal._cpu_between(t_measure, t_end))
    await asyncio.gather(*(scal._client(c, body, t_start + ph, t_measure, t_end, r)
                           for c, ph, r in zip(conns, phases, records, strict=True)))
    for i in range(0, n, scal.CONNECT_BATCH):
        await asyncio.gather(*(c.close() for c in conns[i:i + scal.CONNECT_BATCH]),
                             return_exceptions=True)
    return {"latencies_ms": [x for r in records for x in r.latencies_ms],
            "sent": sum(r.sent for r in records), "timeouts": sum(r.timeouts for r in records),
            "errors": sum(r.errors for r in records), "cpu_s": await cpu}


def load_worker(pipe: Pipe, index: int) -> None:
    """A load process: one trial per ("trial", target, mode, n, id) message."""
    _short_trials()
    while True:
        msg = pipe.recv()
        if msg[0] == "stop":
            return
        _, target, _mode, n, _trial_id = msg
        try:
            result = asyncio.run(_load_trial(pipe, target, n, index))
        except Exception as exc:  # reported to the parent, which stops the run
            result = {"error": f"{type(exc).__name__}: {exc}"}
        pipe.send(result)


LADDER = (100, 150, 200, 250, 300, 400, 500, 600, 800, 1000, 1200, 1600)


@dataclass
class Config:
    """One configuration under test: its label, load target and processes to watch."""

    label: str
    target: tuple
    pids: list[int]
    hub_pids: list[int]
    metrics: Path


def _trial(pool: scal.LoadPool, cfg: Config, n: int) -> dict[str, Any]:
    cpu0, wall0 = [scal._cpu_s(p) for p in cfg.pids + cfg.hub_pids], time.monotonic()
    t = scal.trial(pool, cfg.target, "split", n, None, cfg.metrics)
    # the servers' and the hub's CPU over the whole trial (connecting included), in cores
    used = [scal._cpu_s(p) - c for p, c in zip(cfg.pids + cfg.hub_pids, cpu0, strict=True)]
    wall = time.monotonic() - wall0
    t["server_cpu_frac"] = sum(used[:len(cfg.pids)]) / wall
    t["hub_cpu_frac"] = sum(used[len(cfg.pids):]) / wall if cfg.hub_pids else 0.0
    t["config"] = cfg.label
    print(f"{cfg.label:9s} {n:5d} clients: p50 {t['p50_ms']:6.1f} ms  p95 {t['p95_ms']:7.1f} ms"
          f"  rate {t['achieved_rps']:6.0f}/{t['offered_rps']:.0f}/s  servers CPU "
          f"{t['server_cpu_frac']:.2f}  hub CPU {t['hub_cpu_frac']:.2f}  load CPU "
          f"{t['load_cpu_frac']:.2f}  {'pass' if t['pass'] else 'FAIL'}", flush=True)
    return t


def climb(pool: scal.LoadPool, configs: list[Config], ladder: list[int],
          trials: list[dict[str, Any]], index: int = 0) -> dict[str, int]:
    """Every configuration at each step of ``ladder`` in turn (the order rotating), so all
    see the same machine; a failed trial is repeated once, a configuration that fails twice
    stops. Returns the most clients each passed with."""
    best = {c.label: 0 for c in configs}
    alive = list(configs)
    for step, n in enumerate(ladder):
        k = step % len(alive) if alive else 0
        for cfg in alive[k:] + alive[:k]:
            for attempt in range(2):
                t = _trial(pool, cfg, n)
                t["attempt"], t["climb"] = attempt, index
                trials.append(t)
                if t["pass"]:
                    best[cfg.label] = n
                    break
        alive = [c for c in alive if best[c.label] == n]
        if not alive:
            break
    return best


def measure(args: argparse.Namespace, hub: Any, seeds: dict[str, Path], tmp: Path
            ) -> tuple[dict[str, int], list[dict[str, Any]], list[dict[str, int]]]:
    """All servers at once: one on TCP, one of policy "one" and two of policy "two" on the
    hub (each policy its own queue group), then ``args.repeats`` climbs of the ladder; the
    result is each configuration's median over the climbs."""
    from bench.split_latency import run_dir
    from trainer.hosts.emulation.loop import start_policy_server

    run = run_dir(84)
    trials: list[dict[str, Any]] = []
    hub_pids = [n["pid"] for n in hub.nodes]
    with contextlib.ExitStack() as stack:
        configs = []
        for kind, count in [c for c in CONFIGS if f"{c[0]}x{c[1]}" in args.configs]:
            label = f"{kind} x{count}"
            metrics = tmp / f"metrics-{kind}-{count}.jsonl"
            servers = []
            for i in range(count):
                extra = ["--metrics", str(metrics)]
                if kind == "nexus":
                    policy = POLICIES[count]
                    extra += ["--nexus", hub.url, "--policy", policy, "--nexus-seed",
                              str(seeds[f"{policy}-{i}"])]
                servers.append(stack.enter_context(start_policy_server(run, "split",
                                                                       extra=extra)))
            target = (("tcp", servers[0].port) if kind == "tcp" else
                      ("nexus", hub.url, str(hub.dir / "seeds"), POLICIES[count]))
            configs.append(Config(label, target, [s.pid for s in servers],
                                  [] if kind == "tcp" else hub_pids, metrics))
        pool = scal.LoadPool(args.load_procs, worker=load_worker)
        try:
            runs = []
            for r in range(args.repeats):
                print(f"--- climb {r + 1}/{args.repeats}", flush=True)
                runs.append(climb(pool, configs, [n for n in LADDER if n <= args.cap], trials,
                                  r))
        finally:
            pool.close()
    best = {c.label: int(statistics.median(run[c.label] for run in runs)) for c in configs}
    print("climbs: " + "; ".join(f"{k} {[run[k] for run in runs]}" for k in best), flush=True)
    return best, trials, runs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cap", type=int, default=1000)
    p.add_argument("--load-procs", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3, help="climbs; the figure is the median")
    p.add_argument("--configs", nargs="+", default=[f"{k}x{n}" for k, n in CONFIGS],
                   help="which of tcpx1 nexusx1 nexusx2 to measure")
    args = p.parse_args(argv)
    _short_trials()

    from trainer.services.nexus.hub import Hub, HubConfig

    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        hub = Hub(HubConfig(dir=str(Path(tmp) / "hub"), port=0, cluster_port=0,
                            monitor_port=0))
        per_proc = -(-args.cap // args.load_procs)
        hub.add_devices([f"load{w}-{j}" for w in range(args.load_procs)
                         for j in range(per_proc)])
        seeds = {f"{policy}-{i}": hub.add_server(f"{policy}-{i}", policy)
                 for count, policy in POLICIES.items() for i in range(count)}
        with hub:
            best, trials, runs = measure(args, hub, seeds, Path(tmp))
    if len(best) < len(CONFIGS):
        print(table(["configuration", "clients"], [[k, v] for k, v in best.items()]))
        return 0
    one, two, tcp = best["nexus x1"], best["nexus x2"], best["tcp x1"]
    gap = (one - tcp) / tcp if tcp else float("nan")
    rows = [[label, n, ", ".join(str(run[label]) for run in runs)] for label, n in best.items()]
    text = table(["configuration", "clients at 10 Hz, p95 < 100 ms (median)", "each climb"],
                 rows)
    verdicts = [f"1 -> 2 server processes: {one} -> {two} clients "
                f"({'grows' if two > one else 'does NOT grow'})",
                f"nexus x1 vs tcp x1: {gap:+.0%} (target within {MATCH_FRACTION:.0%}: "
                f"{'met' if abs(gap) <= MATCH_FRACTION else 'NOT met'})"]
    passing = [t for t in trials if t["pass"]]
    load_cpu = {label: max((t["load_cpu_frac"] for t in passing if t["config"] == label),
                           default=None) for label in best}
    print(text)
    print("\n".join(verdicts))
    setup = {"warmup_s": WARMUP_S, "window_s": WINDOW_S, "period_s": scal.PERIOD_S,
             "p95_budget_ms": scal.P95_BUDGET_MS, "load_procs": args.load_procs,
             "server": "pinfactory serve --handler heads --mode split (1 torch thread)",
             "hub": "nats-server, 1 node, NKey auth, no TLS, every client its own connection",
             "command": " ".join(sys.argv), "wall_s": time.monotonic() - t0}
    write_result("nexus_scaleout", {"setup": setup, "best": best, "climbs": runs,
                                    "trials": trials,
                                    "load_cpu_frac_at_best": load_cpu,
                                    "nexus_vs_tcp": gap, "verdicts": verdicts})
    (RESULTS / "nexus_scaleout.md").write_text(text + "\n\n" + "\n".join(verdicts) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
