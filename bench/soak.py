"""Soak: memory, descriptors, threads and disk writes of the device and the server over a long
run (issue 34). Targets: RSS growth <= 1 MB (1,000 kB) per 10^6 decisions after warm-up on both
sides, descriptors and threads flat, disk writes <= 1 kB per 10^3 decisions.

The loop is the deployed one on loopback: `pinfactory serve` (heads, split mode, a device key
store, so every session authenticates by challenge-response) and `pinfactory device run` in a
process of its own: emulated capture (each frame at once, so the loop goes as fast as it can:
`open_soak_emulated`, registered as the ``emulated`` plug-in), the GL encoder on the machine's
driver (Mesa llvmpipe here), the bridge, the HID keyboard on an emulated /dev/hidg0 (a FIFO)
read by the emulated host in this process. The device's live
metrics (``--metrics``) go to a FIFO this process reads; at each record (every ``--sample-s``)
both processes are sampled from /proc: VmRSS and Threads (``status``), open descriptors
(``fd``), bytes sent to the storage layer (``io`` write_bytes; the logs go to files on disk, as
journald would keep them; the FIFOs standing in for device nodes are on /dev/shm). The
device's GL objects come with each metrics record (``gl_objects``: the driver asked about every
name in use plus a margin, `device.gl.objects`), counted per kind and checked flat.

Then ``--churn`` sessions against the same server: connect, authenticate, one DATA, close, one
after another, sampling the server every 1/200 of them.

RSS growth is the slope of a least-squares line over the samples after the first 10% of the
decisions (or sessions), beside the raw first and last samples.

``--nexus``: the same loop through the NEXUS hub (nats-server nodes started by
`trainer.services.nexus.hub`, NKey users for the device and the server), 10^5 decisions by default,
the hub's node sampled too; no churn.

``--faults``: the fault matrix (`tests/device/test_fault_matrix.py`) at length, in one run:
``--restarts`` kills and restarts of the server on the same port (the matrix's server process,
which counts every DATA it answers) and ``--unplugs`` capture unplug/replug cycles (the
device's emulated display, driven through a control FIFO), alternating. Checked as the matrix
checks: ``decisions = actions + timeouts + disconnected + interrupted``, the DATA the servers
answered lie between the actions and the actions plus late, cut-short and in-flight ones (one
per restart), the host received exactly the reports the sink sent, no key held without a
picture or at the end, one reconnect per restart, decisions again after every fault; and the
device's memory flat over the faults (RSS growth <= 1,000 kB per 10^3 faults after warm-up,
descriptors and threads flat). A restart costs about a second (a new server process, then the
device's reconnect backoff), so 1,000 of each take about half an hour.

Writes ``bench/results/soak.json`` and ``soak.png`` (``soak_nexus.*``, ``soak_faults.*`` for
the variants; ``--name`` another stem). Stops by itself after ``--wall-s`` and stops every
process it started on exit.

    .venv/bin/python -m bench.soak [--decisions 1000000] [--churn 10000] [--wall-s 28800]
    .venv/bin/python -m bench.soak --nexus [--decisions 100000]
    .venv/bin/python -m bench.soak --faults [--restarts 1000] [--unplugs 1000]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from bench.common import RESULTS, machine, table, write_result

DECISIONS = 1_000_000
NEXUS_DECISIONS = 100_000
CHURN = 10_000
RESTARTS = UNPLUGS = 1_000
WALL_S = 8 * 3600.0
SAMPLE_S = 1.0
WARMUP_FRACTION = 0.1
RSS_TARGET_KB = 1_000.0  # per 10^6 decisions
DISK_TARGET_BYTES = 1_000.0  # per 10^3 decisions
LOOP_MODE = "84x84@240"  # frames come at once (`open_soak_emulated`); the refresh is unused
FAULT_MODE = "84x84@200"  # while unplugged the source retries once a refresh period
DEVICE_ID = "soak-device"
HELD = frozenset({0x52, 0x04, 0x05})  # the fault servers' chord: Up + A + B
AFTER_FAULT = 5  # decisions answered after a fault before the next one
PROC = Path("/proc")
ROOT = Path(__file__).resolve().parents[1]
CHILD_ENV = {"EGL_PLATFORM": "surfaceless", "PYOPENGL_PLATFORM": "egl"}


# --- /proc ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcSample:
    """One process at one moment: resident memory (kB), threads, open descriptors and the
    bytes it has caused to be sent to the storage layer (None where /proc/PID/io is not
    readable)."""

    rss_kb: int
    threads: int
    fds: int
    write_bytes: int | None


def parse_status(text: str) -> dict[str, int]:
    """VmRSS (kB) and Threads of a /proc/PID/status text; ValueError without them (a zombie
    has no VmRSS)."""
    found: dict[str, int] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "Threads"):
            found[key] = int(value.split()[0])
    if set(found) != {"VmRSS", "Threads"}:
        raise ValueError(f"/proc status without {', '.join({'VmRSS', 'Threads'} - set(found))}")
    return {"rss_kb": found["VmRSS"], "threads": found["Threads"]}


def parse_io(text: str) -> dict[str, int]:
    """The counters of a /proc/PID/io text (rchar, wchar, ..., write_bytes)."""
    out = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and value.strip().isdigit():
            out[key.strip()] = int(value)
    return out


def read_process(pid: int, proc: Path = PROC) -> ProcSample:
    """Sample process ``pid`` from ``proc`` (OSError once it is gone, ValueError for a
    zombie)."""
    base = proc / str(pid)
    status = parse_status((base / "status").read_text())
    fds = len(os.listdir(base / "fd"))
    try:
        write_bytes: int | None = parse_io((base / "io").read_text()).get("write_bytes")
    except PermissionError:
        write_bytes = None
    return ProcSample(status["rss_kb"], status["threads"], fds, write_bytes)


class Sampler:
    """Samples named processes each time `sample` is called, keeping one row per call."""

    def __init__(self, pids: dict[str, int], proc: Path = PROC) -> None:
        self.pids = dict(pids)
        self.proc = proc
        self.rows: list[dict[str, Any]] = []

    def sample(self, x: int, **extra: Any) -> dict[str, Any]:
        row: dict[str, Any] = {"x": x, "t": time.monotonic(), **extra}
        for name, pid in self.pids.items():
            try:
                row[name] = asdict(read_process(pid, self.proc))
            except (OSError, ValueError):  # gone, or exiting
                row[name] = None
        self.rows.append(row)
        return row

    def series(self, name: str) -> list[tuple[int, ProcSample]]:
        """(x, sample) of process ``name``, in order, where it could be read."""
        return [(r["x"], ProcSample(**r[name])) for r in self.rows if r.get(name)]


# --- analysis (pure) ----------------------------------------------------------------------------


def fit_line(xs: Sequence[float], ys: Sequence[float]) -> tuple[float, float]:
    """Least-squares slope and intercept; ValueError without two distinct x."""
    n = len(xs)
    if n != len(ys):
        raise ValueError(f"{n} x values for {len(ys)} y values")
    if n < 2 or min(xs) == max(xs):
        raise ValueError("a line needs at least two distinct x values")
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
    slope = sxy / sxx
    return slope, my - slope * mx


def after_warmup(xs: Sequence[float], fraction: float = WARMUP_FRACTION) -> int:
    """Index of the first sample past the first ``fraction`` of the x range."""
    if not xs:
        return 0
    edge = xs[0] + fraction * (xs[-1] - xs[0])
    return next((i for i, x in enumerate(xs) if x >= edge), len(xs) - 1)


def growth(xs: Sequence[float], ys: Sequence[float], per: float,
           fraction: float = WARMUP_FRACTION) -> dict[str, Any]:
    """Growth of ``ys`` per ``per`` units of ``xs``: the slope of a line fitted to the samples
    after the first ``fraction`` of the x range, with the raw first and last values."""
    k = after_warmup(xs, fraction)
    fitted = list(ys[k:])
    half = len(fitted) // 2
    out: dict[str, Any] = {"first": ys[0] if ys else None, "last": ys[-1] if ys else None,
                           "first_after_warmup": ys[k] if ys else None,
                           # a sawtooth (memory given back and taken again) fits a noisy
                           # line; its peaks tell whether it climbs
                           "max_first_half": max(fitted[:half]) if half else None,
                           "max_second_half": max(fitted[half:]) if half else None,
                           "warmup_x": xs[k] if xs else None, "samples": len(xs),
                           "samples_fitted": len(xs) - k, "per": per, "slope_per": None}
    try:
        slope, _ = fit_line(xs[k:], ys[k:])
    except ValueError:
        return out
    out["slope_per"] = slope * per
    return out


def spread(values: Sequence[int]) -> dict[str, Any]:
    """Min and max, and whether the count is flat: the second half of ``values`` never goes
    above the first half's maximum (a count that jitters by one, as a descriptor of a session
    still closing does, is flat; one that climbs is not)."""
    if not values:
        return {"min": None, "max": None, "flat": None}
    half = len(values) // 2
    flat = max(values[half:]) <= max(values[:half]) if half else True
    return {"min": min(values), "max": max(values), "flat": flat}


def per_thousand(b0: float, b1: float, x0: float, x1: float) -> float | None:
    """Bytes per 10^3 units of x between two samples."""
    return None if x1 <= x0 else (b1 - b0) / (x1 - x0) * 1e3


def process_figures(series: list[tuple[int, ProcSample]], per: float,
                    fraction: float = WARMUP_FRACTION) -> dict[str, Any]:
    """RSS growth, descriptors, threads and disk writes of one process's samples."""
    if not series:
        return {"samples": 0}
    xs = [x for x, _ in series]
    k = after_warmup(xs, fraction)
    fds = [s.fds for _, s in series]
    threads = [s.threads for _, s in series]
    out: dict[str, Any] = {
        "samples": len(series),
        "rss_kb": growth(xs, [s.rss_kb for _, s in series], per, fraction),
        "fds": {**spread(fds), "after_warmup": spread(fds[k:])},
        "threads": {**spread(threads), "after_warmup": spread(threads[k:])},
    }
    wb = [s.write_bytes for _, s in series]
    if all(w is not None for w in wb):
        out["write_bytes"] = {"total": wb[-1] - wb[0],
                              "per_1k_after_warmup": per_thousand(wb[k], wb[-1], xs[k], xs[-1]),
                              "per_1k": per_thousand(wb[0], wb[-1], xs[0], xs[-1])}
    return out


def gl_object_figures(rows: list[dict[str, Any]],
                      fraction: float = WARMUP_FRACTION) -> dict[str, Any] | None:
    """The device's GL objects per kind over the samples that carry them (`spread`, whole run
    and after warm-up); None when none does (a server-only device, or an older device)."""
    counted = [(r["x"], r["gl_objects"]) for r in rows if r.get("gl_objects")]
    if not counted:
        return None
    k = after_warmup([x for x, _ in counted], fraction)
    kinds = sorted({kind for _, c in counted for kind in c})
    out: dict[str, Any] = {}
    for kind in kinds:
        values = [c.get(kind, 0) for _, c in counted]
        out[kind] = {**spread(values), "after_warmup": spread(values[k:])}
    out["flat"] = all(out[kind]["after_warmup"]["flat"] for kind in kinds)
    return out


def gl_objects_line(figures: dict[str, Any] | None) -> str:
    """One sentence of `gl_object_figures`."""
    if not figures:
        return "GL objects: not in the device's records."
    def count(kind: str) -> str:
        low, high = figures[kind]["min"], figures[kind]["max"]
        return f"{kind} {low}" if low == high else f"{kind} {low}-{high}"

    counts = ", ".join(count(k) for k in figures if k != "flat")
    verdict = "flat" if figures["flat"] else "NOT flat"
    return f"GL objects (asked of the driver): {counts}; {verdict}."


def verdicts(figures: dict[str, Any], rss_target_kb: float | None = RSS_TARGET_KB,
             disk_target: float | None = DISK_TARGET_BYTES) -> dict[str, bool | None]:
    """Each target met (None where there is no figure or no target)."""
    slope = figures.get("rss_kb", {}).get("slope_per")
    disk = figures.get("write_bytes", {}).get("per_1k_after_warmup")
    return {"rss": None if slope is None or rss_target_kb is None else slope <= rss_target_kb,
            "fds_flat": figures.get("fds", {}).get("after_warmup", {}).get("flat"),
            "threads_flat": figures.get("threads", {}).get("after_warmup", {}).get("flat"),
            "disk": None if disk is None or disk_target is None else disk <= disk_target}


# --- the pieces of a run --------------------------------------------------------------------------


def servable_run() -> Path:
    """The small PPO + MiniConv-4 run the split benches serve (trained once, cached)."""
    from bench.split_latency import run_dir

    return run_dir(84)


def bundle_for(run: Path, out: Path) -> Path:
    """The run's encoder compiled for llvmpipe by `pinfactory export`."""
    from device.command_line import main as cli

    if not (out / "manifest.json").exists():
        if cli(["export", str(run), "--profile", "llvmpipe", "--out", str(out), "--force"]):
            raise RuntimeError("pinfactory export failed")
    return out


def memory_dir(stack: contextlib.ExitStack) -> Path:
    """A private directory on a memory filesystem (/dev/shm) for the FIFOs that stand in for
    device nodes, as /dev/hidg0 is on devtmpfs: a FIFO on a disk filesystem dirties its inode
    on every write (its mtime), which /proc/PID/io counts as bytes written to disk."""
    shm = Path("/dev/shm")
    where = shm if shm.is_dir() and os.access(shm, os.W_OK) else None
    return Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="pinfactory-soak-",
                                                                dir=where)))


def write_private(path: Path, text: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def device_toml(path: Path, *, node: Path, mode: str, bundle: Path | None,
                server: dict[str, Any], mapping: str = "keys") -> Path:
    """A device.toml: emulated capture at ``mode``, the GL encoder on ``bundle`` (split; None:
    server-only frames), ``server`` the [server] table, actions as HID reports on ``node``."""
    encoder = (f'mode = "split"\nbundle = "{bundle}"\nexecutor = "gl"\nrenderer = "any"'
               if bundle is not None else 'mode = "server-only"')
    table_text = "\n".join(f"{k} = {json.dumps(v)}" for k, v in server.items())
    path.write_text(f"""[server]
{table_text}
[encoder]
{encoder}
[capture]
type = "emulated"
mode = "{mode}"
[control]
deadline_ms = 2000
[actuator]
type = "hid"
mapping = "{mapping}"
node = "{node}"
""")
    return path


class EmulatedUsbHost:
    """The emulated host on the device's emulated /dev/hidg0: a thread polls the endpoint
    and keeps the host's state (its event list trimmed: a soak makes millions of edges)."""

    def __init__(self, path: Path) -> None:
        from device.hid.descriptors import KEYBOARD
        from device.hid.emulated import EmulatedGadgetEndpoint
        from device.hid.host import EmulatedHost

        self.host = EmulatedHost()
        self.endpoint = EmulatedGadgetEndpoint(path, KEYBOARD, self.host)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="usb-host")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.endpoint.poll()
            del self.host.events[:]
            time.sleep(0.002)

    @property
    def held(self) -> tuple[frozenset[int], int, int]:
        h = self.host
        return h.keys, h.modifiers, h.buttons

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(5)
        self.endpoint.poll()
        self.endpoint.close()


class DeviceProcess:
    """A device run in its own process: stdout kept for the summary, stderr (its log) in a
    file on disk, stopped (SIGTERM, then SIGKILL) by `stop`."""

    def __init__(self, argv: list[str], log_path: Path,
                 env: dict[str, str] | None = None) -> None:
        self.log_path = log_path
        with open(log_path, "wb") as log:
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log,
                                         stdin=subprocess.DEVNULL, cwd=ROOT,
                                         env={**CHILD_ENV, **os.environ, **(env or {})})
        self.pid = self.proc.pid

    def finish(self, timeout: float = 60.0) -> tuple[dict[str, Any] | None, int]:
        """Wait for the end; its summary line (None if it printed none) and status."""
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            out, _ = self.proc.communicate()
        lines = [ln for ln in out.decode(errors="replace").splitlines() if ln.startswith("{")]
        return (json.loads(lines[-1]) if lines else None), self.proc.returncode

    def log_tail(self, n: int = 10) -> str:
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])

    def stop(self, grace_s: float = 10.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def metric_records(path: Path, alive: Callable[[], bool], deadline: float) -> Iterator[dict]:
    """The JSON records a device writes to the FIFO ``path`` until it closes it, the device
    ends, or monotonic time ``deadline`` passes."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # no writer needed to open
    buf, seen_writer = b"", False
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.5)
            if not ready:
                if not alive():
                    return
                continue
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                continue
            if not chunk:  # no writer: not yet opened, or closed
                if seen_writer or not alive():
                    return
                time.sleep(0.05)
                continue
            seen_writer = True
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                if line.strip():
                    yield json.loads(line)
    finally:
        os.close(fd)


class Progress:
    """A line every ``every_s`` seconds."""

    def __init__(self, every_s: float = 15.0) -> None:
        self.every_s = every_s
        self.t0 = self.last = time.monotonic()

    def due(self) -> bool:
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            return True
        return False

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.t0


def _rss(row: dict[str, Any], name: str) -> str:
    s = row.get(name)
    return f"{s['rss_kb'] / 1024:.1f} MB" if s else "-"


# --- the loop and the churn --------------------------------------------------------------------


def run_loop(args: argparse.Namespace, work: Path, deadline: float) -> dict[str, Any]:
    """The device loop (TCP or the hub), then the churn (TCP); samples and figures."""
    from trainer.hosts.emulation.loop import start_policy_server

    run = servable_run()
    bundle = bundle_for(run, work / "bundle")
    decisions = args.decisions or (NEXUS_DECISIONS if args.nexus else DECISIONS)
    with contextlib.ExitStack() as stack:
        pids: dict[str, int] = {}
        if args.nexus:
            from trainer.services.nexus.hub import Hub, HubConfig

            hub = Hub(HubConfig(dir=str(work / "hub"), port=0, cluster_port=0, monitor_port=0))
            device_seed = hub.add_device(DEVICE_ID)
            server_seed = hub.add_server("soak-server", "default")
            stack.enter_context(hub)
            server = stack.enter_context(start_policy_server(
                run, "split", extra=["--nexus", hub.url, "--nexus-seed", str(server_seed)]))
            server_table: dict[str, Any] = {"transport": "nexus", "hub": hub.url,
                                            "hub_seed_file": str(device_seed),
                                            "policy": "default", "device_id": DEVICE_ID}
            pids["hub"] = hub.nodes[0]["pid"]
            key = None
        else:
            from bridge import KeyStore, generate_key

            key = generate_key()
            keys_file = work / "keys.json"
            KeyStore({DEVICE_ID: key}).save(keys_file)
            key_file = write_private(work / "device.key", key.hex())
            server = stack.enter_context(start_policy_server(run, "split", keys_file))
            server_table = {"host": "127.0.0.1", "port": server.port, "device_id": DEVICE_ID,
                            "key_file": str(key_file)}
        pids["server"] = server.pid
        nodes = memory_dir(stack)
        usb = EmulatedUsbHost(nodes / "hidg0")
        stack.callback(usb.close)
        config = device_toml(work / "device.toml", node=nodes / "hidg0", mode=args.mode,
                             bundle=bundle, server=server_table)
        fifo = nodes / "metrics.fifo"
        os.mkfifo(fifo, 0o600)
        device = start_device(["--config", str(config), "--decisions", str(decisions),
                               "--metrics", str(fifo), "--metrics-interval",
                               str(args.sample_s)], work / "device.log")
        stack.callback(device.stop)
        pids["device"] = device.pid
        sampler = Sampler(pids)
        progress = Progress()
        stopped_by_wall = False
        server_log0 = len(server.stderr_text().encode())
        print(f"soak: {decisions:,} decisions, device pid {device.pid}, server pid "
              f"{server.pid}{' (through the NEXUS hub)' if args.nexus else ''}", flush=True)
        last: dict[str, Any] = {}
        for rec in metric_records(fifo, lambda: device.proc.poll() is None, deadline):
            if not rec.get("connected"):
                continue  # the last record, written after the connection closed
            last = sampler.sample(rec["decisions"], rate=rec.get("decisions_per_s"),
                                  reconnects=rec.get("reconnects"),
                                  timeouts=rec.get("timeouts"),
                                  gl_objects=rec.get("gl_objects"))
            if progress.due():
                print(f"  {progress.elapsed:6.0f} s  {rec['decisions']:>9,} decisions  "
                      f"{rec.get('decisions_per_s', 0):6.0f}/s  device {_rss(last, 'device')}"
                      f"  server {_rss(last, 'server')}", flush=True)
        if device.proc.poll() is None and time.monotonic() >= deadline:
            stopped_by_wall = True
            device.proc.terminate()
        loop_wall = progress.elapsed
        summary, status = device.finish()
        if summary is None:
            raise RuntimeError(f"device run ended (status {status}) without a summary:\n"
                               f"{device.log_tail()}")
        logs = {"device_log_bytes": device.log_path.stat().st_size,
                "server_log_bytes": len(server.stderr_text().encode()) - server_log0}
        loop = {"decisions": summary["decisions"], "wall_s": loop_wall,
                "decisions_per_s": summary["decisions"] / max(loop_wall, 1e-9),
                "stopped_by_wall": stopped_by_wall, "summary": summary,
                "host_reports": usb.host.reports, **logs,
                "figures": {name: process_figures(sampler.series(name), 1e6)
                            for name in ("device", "server", "hub") if name in pids},
                "gl_objects": gl_object_figures(sampler.rows),
                "samples": sampler.rows}
        loop["verdicts"] = {name: verdicts(f) for name, f in loop["figures"].items()}
        churn = None
        if not args.nexus and args.churn and time.monotonic() < deadline:
            churn = run_churn(server.pid, server.port, key, args.churn, deadline)
            churn["server_log_bytes"] = (len(server.stderr_text().encode()) - server_log0
                                         - logs["server_log_bytes"])
    return {"loop": loop, "churn": churn}


async def _churn(port: int, key: bytes | None, n: int, on_sample: Callable[[int], None],
                 every: int, deadline: float) -> dict[str, Any]:
    from bench.split_scalability import payload
    from bridge import ConnectionClosed, Data, RemoteError, connect_tcp

    body = payload("split")
    done = errors = 0
    on_sample(0)
    for i in range(n):
        if time.monotonic() >= deadline:
            break
        try:
            conn = await connect_tcp("127.0.0.1", port, device_id=DEVICE_ID, key=key,
                                     timeout=10.0)
            try:
                await conn.request(Data(0, i + 1, body), timeout=10.0)
            finally:
                await conn.close()
        except (ConnectionClosed, RemoteError, OSError, TimeoutError, asyncio.TimeoutError):
            errors += 1
        done += 1
        if done % every == 0 or done == n:
            on_sample(done)
    return {"sessions": done, "errors": errors}


def run_churn(pid: int, port: int, key: bytes | None, n: int,
              deadline: float) -> dict[str, Any]:
    """``n`` authenticated sessions (connect, HELLO, one DATA, close) one after another."""
    sampler = Sampler({"server": pid})
    every = max(1, n // 200)
    progress = Progress()

    def on_sample(done: int) -> None:
        row = sampler.sample(done)
        if progress.due():
            print(f"  churn {done:>7,} sessions  server {_rss(row, 'server')}, "
                  f"{(row.get('server') or {}).get('fds')} fds", flush=True)

    print(f"churn: {n:,} sessions against the same server", flush=True)
    res = asyncio.run(_churn(port, key, n, on_sample, every, deadline))
    res.update(wall_s=progress.elapsed, sessions_per_s=res["sessions"] / max(progress.elapsed,
                                                                              1e-9),
               stopped_by_wall=res["sessions"] < n,
               figures=process_figures(sampler.series("server"), 1e3), samples=sampler.rows)
    return res


# --- the faults ------------------------------------------------------------------------------


def open_soak_emulated(section: Any) -> Any:
    """The ``emulated`` capture plug-in of the soak's device process: every frame at once
    (no waiting for a refresh: the loop goes as fast as it can) or, where
    $PINFACTORY_SOAK_CONTROL names a FIFO (`ControlLine`), at the mode's refresh rate (a run
    on the fallback must still wait for frames, or its loop never lets the reconnect run)
    and unplugged and plugged by that FIFO's lines ("unplug", "plug")."""
    from device.capture.emulated import open_emulated

    path = os.environ.get("PINFACTORY_SOAK_CONTROL")
    source = open_emulated(section, realtime=bool(path))

    def follow() -> None:
        fd = os.open(path, os.O_RDWR)  # never blocks, never sees an end of file
        with os.fdopen(fd, "r") as lines:
            for line in lines:
                command = line.strip()
                if command in ("unplug", "plug"):
                    getattr(source, command)()

    if path:
        threading.Thread(target=follow, daemon=True, name="soak-control").start()
    return source


DEVICE_WRAPPER = """
import sys
from device.capture.source import register_source
from device.command_line import main
register_source("emulated", "bench.soak:open_soak_emulated")
sys.exit(main(["device", "run", *sys.argv[1:]]))
"""
"""`pinfactory device run ARGS...` with `open_soak_emulated` as its emulated capture."""


def start_device(args: list[str], log_path: Path, control: Path | None = None) -> DeviceProcess:
    """`DEVICE_WRAPPER` with ``args`` in a process of its own."""
    env = {"PINFACTORY_SOAK_CONTROL": str(control)} if control is not None else {}
    return DeviceProcess([sys.executable, "-c", DEVICE_WRAPPER, *args], log_path, env)


class ControlLine:
    """This process's end of the control FIFO of `open_controlled_emulated`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        os.mkfifo(path, 0o600)
        self._fd: int | None = None

    def send(self, command: str, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while self._fd is None:
            try:
                self._fd = os.open(self.path, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:  # ENXIO: the device has not opened its end yet
                if time.monotonic() > end:
                    raise RuntimeError("the device never opened its capture control") from None
                time.sleep(0.05)
        os.write(self._fd, (command + "\n").encode())

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _wait(cond: Callable[[], bool], alive: Callable[[], bool], timeout: float = 30.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if not alive():
            return cond()
        time.sleep(0.005)
    return cond()


def fault_run(work: Path, restarts: int, unplugs: int, *, bundle: Path | None = None,
              mode: str = FAULT_MODE, gap_s: float = 0.25, deadline: float | None = None,
              log: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """One device run through ``restarts`` server restarts and ``unplugs`` capture unplugs
    (alternating), with the matrix's servers and host; its summary, the DATA the servers
    answered, what the host received, what was violated, and device samples per fault."""
    from tests.device.run_support import ServerProcess

    deadline = deadline if deadline is not None else time.monotonic() + WALL_S
    violations: list[str] = []
    answered = 0
    last_seq = 0
    with contextlib.ExitStack() as stack:
        nodes = memory_dir(stack)
        usb = EmulatedUsbHost(nodes / "hidg0")
        stack.callback(usb.close)
        server = ServerProcess()
        stack.callback(lambda: server.kill())
        port = server.port
        config = device_toml(work / "device.toml", node=nodes / "hidg0", mode=mode,
                             bundle=bundle, server={"port": port, "device_id": DEVICE_ID},
                             mapping="chord")
        control = ControlLine(nodes / "capture.control")
        stack.callback(control.close)
        device = start_device(["--config", str(config)], work / "device.log", control.path)
        stack.callback(device.stop)
        alive = lambda: device.proc.poll() is None  # noqa: E731
        sampler = Sampler({"device": device.pid})
        if not _wait(lambda: server.received >= 10 and usb.held[0] == HELD, alive, 60):
            raise RuntimeError(f"the device never got going:\n{device.log_tail()}")
        sampler.sample(0, answered=server.received)
        progress = Progress()
        done_r = done_u = 0
        for i in range(max(restarts, unplugs)):
            if time.monotonic() >= deadline or not alive():
                break
            if i < restarts:
                server.kill()  # the kernel closes its end of the connection
                answered += server.received
                last_seq = server.seqs[-1] if server.seqs else last_seq
                time.sleep(gap_s)  # the gap: the device decides on its own ("hold")
                if usb.held[0] != HELD:
                    violations.append(f"restart {i}: keys {sorted(usb.held[0])} in the gap, "
                                      "not the held chord")
                server = ServerProcess(port)
                if not _wait(lambda s=server: s.received >= AFTER_FAULT, alive):
                    violations.append(f"restart {i}: no decisions after it")
                elif server.seqs[0] <= last_seq:
                    violations.append(f"restart {i}: sequence went back ({server.seqs[0]} "
                                      f"after {last_seq})")
                done_r += 1
            if i < unplugs:
                control.send("unplug")
                time.sleep(0.1)  # the decision in progress at the unplug, if any, is over
                during = server.received
                time.sleep(gap_s)
                gap = server.received - during
                held = usb.held
                control.send("plug")
                if gap:
                    violations.append(f"unplug {i}: {gap} decisions without a signal")
                if held != (frozenset(), 0, 0):
                    violations.append(f"unplug {i}: held without a signal: {held}")
                if not _wait(lambda d=during, s=server: s.received >= d + AFTER_FAULT, alive):
                    violations.append(f"unplug {i}: no decisions after it")
                done_u += 1
            sampler.sample(done_r + done_u, answered=answered + server.received)
            if progress.due():
                row = sampler.rows[-1]
                log(f"  {progress.elapsed:6.0f} s  {done_r} restarts, {done_u} unplugs, "
                    f"{answered + server.received:,} answered, device {_rss(row, 'device')}")
        device.proc.send_signal(signal.SIGTERM)
        summary, status = device.finish()
        server.kill()
        answered += server.received
        usb.close()
    if summary is None:
        raise RuntimeError(f"device ended (status {status}) without a summary")
    return {"restarts": done_r, "unplugs": done_u, "summary": summary, "answered": answered,
            "device_log_bytes": device.log_path.stat().st_size,
            "host_reports": usb.host.reports, "held_at_end": usb.held, "status": status,
            "violations": violations, "wall_s": progress.elapsed,
            "figures": process_figures(sampler.series("device"), 1e3),
            "samples": sampler.rows}


def fault_identity(result: dict[str, Any]) -> list[str]:
    """What the matrix's accounting finds wrong in a `fault_run` result (empty: nothing)."""
    s, sink = result["summary"], result["summary"]["sink"]
    out = list(result["violations"])
    counted = s["actions"] + s["timeouts"] + s["disconnected"] + s["interrupted"]
    if s["decisions"] != counted:
        out.append(f"decisions {s['decisions']} != actions + timeouts + disconnected + "
                   f"interrupted = {counted}")
    ceiling = s["actions"] + s["timeouts"] + s["interrupted"] + result["restarts"]
    if not s["actions"] <= result["answered"] <= ceiling:
        out.append(f"answered {result['answered']} outside [actions {s['actions']}, {ceiling}]")
    if result["host_reports"] != sink.get("SENT", 0) or not set(sink) <= {"SENT"}:
        out.append(f"host received {result['host_reports']} reports, sink {sink}")
    if s["reconnects"] != result["restarts"]:
        out.append(f"{s['reconnects']} reconnects for {result['restarts']} restarts")
    if s["no_signal"] < result["unplugs"]:
        out.append(f"no_signal {s['no_signal']} for {result['unplugs']} unplugs")
    if tuple(result["held_at_end"]) != (frozenset(), 0, 0):
        out.append(f"held at the end: {result['held_at_end']}")
    return out


# --- output ----------------------------------------------------------------------------------


def _kb(v: float | None) -> str:
    return "-" if v is None else f"{v:,.0f}"


def _range(d: dict[str, Any]) -> str:
    return "-" if d.get("min") is None else f"{d['min']}-{d['max']}"


def _ok(v: bool | None) -> str:
    return {True: "yes", False: "NO", None: "-"}[v]


def figures_table(rows: list[tuple[str, dict[str, Any], dict[str, Any]]], unit: str) -> str:
    headers = ["process", "RSS first kB", "RSS after warm-up kB", "RSS last kB",
               f"RSS growth kB per {unit} (fit)", "RSS peak kB, 1st / 2nd half after warm-up",
               "fds min-max (after warm-up)",
               "threads min-max (after warm-up)", "disk B per 10^3 (after warm-up)",
               "RSS / fds / threads / disk met"]
    body = []
    for name, f, v in rows:
        r = f.get("rss_kb", {})
        wb = f.get("write_bytes", {})
        fds, threads = f.get("fds", {}), f.get("threads", {})
        body.append([name, _kb(r.get("first")), _kb(r.get("first_after_warmup")),
                     _kb(r.get("last")), _kb(r.get("slope_per")),
                     f"{_kb(r.get('max_first_half'))} / {_kb(r.get('max_second_half'))}",
                     f"{_range(fds)} ({_range(fds.get('after_warmup', {}))})",
                     f"{_range(threads)} ({_range(threads.get('after_warmup', {}))})",
                     _kb(wb.get("per_1k_after_warmup")),
                     " / ".join(_ok(v.get(k)) for k in ("rss", "fds_flat", "threads_flat",
                                                         "disk"))])
    return table(headers, body)


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [p for p in ("loop", "churn", "faults") if result.get(p)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    labels = {"loop": "decisions", "churn": "sessions (connect, HELLO, DATA, close)",
              "faults": "faults (server restarts + capture unplugs)"}
    for ax, panel in zip(axes[0], panels, strict=True):
        rows = result[panel]["samples"]
        for name in ("device", "server", "hub"):
            pts = [(r["x"], r[name]["rss_kb"]) for r in rows if r.get(name)]
            if pts:
                first = pts[0][1]
                ax.plot([x for x, _ in pts], [y - first for _, y in pts],
                        label=f"{name} (first sample {first / 1024:,.1f} MB)")
        ax.set(xlabel=labels[panel], ylabel="VmRSS above the first sample (kB)", title=panel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_loop(result: dict[str, Any], args: argparse.Namespace) -> str:
    loop, churn = result["loop"], result["churn"]
    lines = []
    if loop:
        rows = [(n, loop["figures"][n], loop["verdicts"][n]) for n in loop["figures"]]
        s = loop["summary"]
        lines += [f"## Device loop: {loop['decisions']:,} decisions in {loop['wall_s']:.0f} s "
                  f"({loop['decisions_per_s']:.0f}/s){' via the NEXUS hub' if args.nexus else ''}"
                  f"{', stopped by --wall-s' if loop['stopped_by_wall'] else ''}", "",
                  figures_table(rows, "10^6 decisions"), "",
                  f"actions {s['actions']:,}, timeouts {s['timeouts']}, disconnected "
                  f"{s['disconnected']}, reconnects {s['reconnects']}; host reports "
                  f"{loop['host_reports']:,}; log bytes device {loop['device_log_bytes']:,}, "
                  f"server {loop['server_log_bytes']:,}. "
                  f"{gl_objects_line(loop.get('gl_objects'))}"]
    if churn:
        f = churn["figures"]
        lines += ["", f"## Churn: {churn['sessions']:,} sessions in {churn['wall_s']:.0f} s "
                  f"({churn['sessions_per_s']:.0f}/s), {churn['errors']} errors", "",
                  figures_table([("server", f, verdicts(f, None, None))],
                                "10^3 sessions"), "",
                  f"server log bytes during the churn: {churn['server_log_bytes']:,}"]
    return "\n".join(lines)


def main_loop(args: argparse.Namespace) -> int:
    name = result_name(args)
    with tempfile.TemporaryDirectory(prefix="pinfactory-soak-") as tmp:
        t0 = time.monotonic()
        result = run_loop(args, Path(tmp), t0 + args.wall_s)
    setup = {"command": " ".join(sys.argv), "mode": args.mode, "sample_s": args.sample_s,
             "warmup_fraction": WARMUP_FRACTION, "rss_target_kb_per_1e6": RSS_TARGET_KB,
             "disk_target_bytes_per_1e3": DISK_TARGET_BYTES, "load_average": os.getloadavg()}
    return write_loop(name, result, setup, args)


def write_loop(name: str, result: dict[str, Any], setup: dict[str, Any],
               args: argparse.Namespace) -> int:
    text = report_loop(result, args)
    print(text)
    write_result(name, {"setup": setup, **result})
    plot(result, RESULTS / f"{name}.png")
    (RESULTS / f"{name}.md").write_text(text + f"\n\nMachine: {machine()}\n")
    print(f"wrote {RESULTS / name}.json, .md and .png")
    return 0


def series_of(rows: list[dict[str, Any]], name: str) -> list[tuple[int, ProcSample]]:
    """`Sampler.series` of saved rows."""
    return [(r["x"], ProcSample(**r[name])) for r in rows if r.get(name)]


def reanalyse(args: argparse.Namespace) -> int:
    """Figures, tables and plots again from the samples a run saved."""
    name = result_name(args)
    saved = json.loads((RESULTS / f"{name}.json").read_text())
    saved.pop("machine", None)
    if args.faults:
        res = saved["faults"]
        res["figures"] = process_figures(series_of(res["samples"], "device"), 1e3)
        res["held_at_end"] = (frozenset(res["held_at_end"][0]), *res["held_at_end"][1:])
        return write_faults(res, saved["setup"], name)
    loop, churn = saved["loop"], saved.get("churn")
    names = [n for n in ("device", "server", "hub") if n in loop["figures"]]
    loop["figures"] = {n: process_figures(series_of(loop["samples"], n), 1e6) for n in names}
    loop["verdicts"] = {n: verdicts(f) for n, f in loop["figures"].items()}
    if churn:
        churn["figures"] = process_figures(series_of(churn["samples"], "server"), 1e3)
    return write_loop(name, {"loop": loop, "churn": churn}, saved["setup"], args)


def main_faults(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="pinfactory-soak-faults-") as tmp:
        work = Path(tmp)
        bundle = None if args.server_only else bundle_for(servable_run(), work / "bundle")
        print(f"faults: {args.restarts} server restarts and {args.unplugs} capture unplugs in "
              "one device run", flush=True)
        res = fault_run(work, args.restarts, args.unplugs, bundle=bundle,
                        deadline=time.monotonic() + args.wall_s,
                        log=lambda line: print(line, flush=True))
    return write_faults(res, {"command": " ".join(sys.argv), "load_average": os.getloadavg()},
                        result_name(args))


def result_name(args: argparse.Namespace) -> str:
    """The results' file stem: ``--name``, else soak, soak_nexus or soak_faults."""
    return args.name or ("soak_faults" if args.faults else "soak_nexus" if args.nexus
                         else "soak")


def write_faults(res: dict[str, Any], setup: dict[str, Any], name: str = "soak_faults") -> int:
    wrong = fault_identity(res)
    faults = res["restarts"] + res["unplugs"]
    f = res["figures"]
    v = verdicts(f, rss_target_kb=RSS_TARGET_KB, disk_target=None)
    s = res["summary"]
    text = "\n".join([
        f"## Faults: {res['restarts']} server restarts, {res['unplugs']} capture unplugs in "
        f"{res['wall_s']:.0f} s", "",
        figures_table([("device", f, v)], "10^3 faults"), "",
        f"decisions {s['decisions']:,} = actions {s['actions']:,} + timeouts {s['timeouts']} + "
        f"disconnected {s['disconnected']} + interrupted {s['interrupted']}; answered "
        f"{res['answered']:,}; host reports {res['host_reports']:,} (sink {s['sink']}); "
        f"reconnects {s['reconnects']}; no_signal {s['no_signal']}; device log "
        f"{res['device_log_bytes']:,} bytes ({res['device_log_bytes'] / max(1, faults):,.0f} "
        "per fault)",
        "identity: " + ("holds" if not wrong else f"VIOLATED ({len(wrong)}): "
                        + "; ".join(wrong[:5]))])
    print(text)
    res["held_at_end"] = [sorted(res["held_at_end"][0]), *res["held_at_end"][1:]]
    write_result(name, {"setup": setup, "faults": res, "identity_violations": wrong})
    plot({"faults": res}, RESULTS / f"{name}.png")
    (RESULTS / f"{name}.md").write_text(text + f"\n\nMachine: {machine()}\n")
    return 0 if not wrong else 1


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--decisions", type=int, default=0,
                   help=f"device decisions (default {DECISIONS:,}; --nexus {NEXUS_DECISIONS:,})")
    p.add_argument("--churn", type=int, default=CHURN,
                   help=f"server sessions after the loop (default {CHURN:,}; 0: none)")
    p.add_argument("--nexus", action="store_true", help="the loop through the NEXUS hub")
    p.add_argument("--faults", action="store_true",
                   help="server restarts and capture unplugs in one run, instead of the loop")
    p.add_argument("--restarts", type=int, default=RESTARTS, help="--faults: server restarts")
    p.add_argument("--unplugs", type=int, default=UNPLUGS, help="--faults: capture unplugs")
    p.add_argument("--server-only", action="store_true",
                   help="--faults: raw frames instead of the GL encoder")
    p.add_argument("--mode", default=LOOP_MODE, help=f"emulated capture mode (default "
                                                      f"{LOOP_MODE})")
    p.add_argument("--sample-s", type=float, default=SAMPLE_S,
                   help=f"seconds between samples (default {SAMPLE_S:g})")
    p.add_argument("--wall-s", type=float, default=WALL_S,
                   help=f"stop by itself after this many seconds (default {WALL_S:g})")
    p.add_argument("--name", help="result file stem in bench/results (default soak, "
                                  "soak_nexus or soak_faults)")
    p.add_argument("--reanalyse", action="store_true",
                   help="figures, tables and plot again from the saved JSON (with --nexus or "
                        "--faults: that variant's) without measuring")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # a SIGTERM unwinds like Ctrl-C, so every process started here is stopped
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    os.environ.update({k: v for k, v in CHILD_ENV.items() if k not in os.environ})
    if args.reanalyse:
        return reanalyse(args)
    return main_faults(args) if args.faults else main_loop(args)


if __name__ == "__main__":
    sys.exit(main())
