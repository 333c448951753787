"""Decision latency vs link bandwidth, split policy vs server-only (thesis Table 7.5).

The policy server (`pinfactory serve`) runs in one network namespace and the device in another,
joined by a veth pair shaped with tbf to 10, 25, 50 and 100 Mb/s (`trainer.library.net`). The device
is `device.runtime.DeviceRuntime` fed by an in-memory capture source; decision latency is its
latency: observation available on the device -> ACTION received. In split mode that includes
the device encoder (`push_frame`: upload, preprocess, MiniConv passes, readback), the transfer
of the K x X/8 x X/8 uint8 map and the server head; in server-only mode the transfer of the raw
4 X^2 byte RGBA frame and the whole network on the server. The device encoder is the GL
executor (llvmpipe here) and, as a second device-compute figure, the torch MiniConv encoder.
X = 84 uses a short PPO run on pixel CartPole, X = 400 an untrained policy of the same
architecture (weights do not change timings). Writes ``bench/results/split_latency.json``,
``.md`` and ``.png``.

    .venv/bin/python -m bench.split_latency [--decisions 100] [--sizes 84 400]
        [--bandwidths 10 25 50 100] [--reanalyse]     # needs root; ~6 min
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, machine, table, write_result
from trainer.hosts.emulation.loop import policy_server
from trainer.library.net.netns import NetnsLink, burst_bytes

RUNS = Path(tempfile.gettempdir()) / "pinfactory-split-bench-runs"
SIZES = (84, 400)
BANDWIDTHS = (10, 25, 50, 100)
K, N_STRIDE2 = 4, 3  # miniconv-4: 4 output channels after 3 stride-2 stages
DEVICE_ENCODERS = ("gl", "torch")
WARMUP = 5
PYTHON = [sys.executable]


# --- training runs the server can load ---------------------------------------------------------


def run_dir(size: int) -> Path:
    """A servable run for encoder input `size` (made once, cached under the temp dir)."""
    out = RUNS / f"miniconv-4-{size}"
    if (out / "model.zip").exists() and (out / "encoder.json").exists():
        return out
    if size == 84:
        from trainer.library.training import TrainConfig, train

        train(TrainConfig(steps=256, out=str(out), progress=False, tensorboard=False))
    else:
        _untrained_run(size, out)
    return out


def _untrained_run(size: int, out: Path) -> None:
    """PPO + MiniConv-4 on a (3*3, size, size) image space, saved like `pinfactory train`."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from trainer.library.extractor import policy_kwargs_for
    from trainer.library.training import TrainConfig, save_run

    class Blank(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (9, size, size), np.uint8)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            return np.zeros(self.observation_space.shape, np.uint8), {}

        def step(self, action: Any):
            return np.zeros(self.observation_space.shape, np.uint8), 0.0, True, False, {}

    model = PPO("CnnPolicy", DummyVecEnv([Blank]), n_steps=8, batch_size=8, seed=0,
                policy_kwargs=policy_kwargs_for("miniconv-4"))
    save_run(model, TrainConfig(out=str(out), steps=0, tensorboard=False),
             extra={"untrained": True, "input": size})


# --- the device process (runs in the device namespace) ----------------------------------------


class _Frames:
    """A capture source that always has the next frame ready (observation available now)."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        from device.capture.source import DisplayMode

        h, w, _ = frames[0].shape
        self.mode = DisplayMode(w, h, 60.0)
        self.frames = frames
        self.index = 0

    async def next_frame(self) -> Any:
        from device.capture.source import CapturedFrame

        self.index += 1
        return CapturedFrame(self.frames[self.index % len(self.frames)], self.index,
                             time.monotonic())

    def close(self) -> None:
        pass


class TorchEncoder:
    """The device encoder computed by torch on the CPU, with the GL executor's interface."""

    name = "torch"

    def __init__(self, spec: Any, weights: dict[str, np.ndarray]) -> None:
        import torch

        from trainer.library.miniconv import MiniConvEncoder

        self.torch = torch
        self.spec = spec
        self.encoder = MiniConvEncoder(spec).eval()
        self.encoder.load_weights(weights)
        self.stack: deque[np.ndarray] = deque(maxlen=spec.frame_stack)

    def push_frame(self, frame: np.ndarray, crop: Any = None) -> np.ndarray:
        from shaders.preprocess import preprocess_frame

        rgb = preprocess_frame(frame, self.spec.height, self.spec.width)[..., :3]
        if not self.stack:
            self.stack.extend([rgb] * self.spec.frame_stack)
        self.stack.append(rgb)
        obs = np.concatenate(self.stack, axis=-1)
        x = self.torch.from_numpy(obs).permute(2, 0, 1)[None].float() / 255.0
        return self.encoder.encode_uint8(x)[0].numpy()

    def reset(self) -> None:
        self.stack.clear()

    def close(self) -> None:
        pass


def open_device_encoder(kind: str, run: Path) -> Any:
    from shaders.encoder_file import EncoderFile

    ef = EncoderFile.load(run)
    if kind == "torch":
        return TorchEncoder(ef.spec, ef.weights)
    from device.executors import open_executor

    return open_executor(kind, ef.spec, ef.weights)


async def device_decisions(run: Path, host: str, port: int, encoder_kind: str | None,
                           decisions: int) -> dict[str, Any]:
    """Warm up, then time `decisions` decisions through `DeviceRuntime`."""
    from bridge import connect_tcp
    from device.runtime import DeviceRuntime, RunStats
    from shaders.encoder_file import EncoderFile

    spec = EncoderFile.load(run).spec
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (spec.height, spec.width, 4), np.uint8) for _ in range(4)]
    encoder = open_device_encoder(encoder_kind, run) if encoder_kind else None
    connect = functools.partial(connect_tcp, host, port, device_id="bench-device", key=None)
    runtime = DeviceRuntime(_Frames(frames), encoder, lambda action: None, connect,
                            deadline_s=30.0)
    try:
        await runtime.connect_first()
        await runtime.run(WARMUP)
        runtime.stats = RunStats()
        await runtime.run(decisions)
        await runtime.close()
    finally:
        if encoder is not None:
            encoder.close()
    s = runtime.stats
    return {"decisions": s.actions, "timeouts": s.timeouts, "disconnected": s.disconnected,
            "latency_ms": list(s.latency_ms), "encode_ms": list(s.encode_ms),
            "bytes_per_decision": s.bytes_sent / max(1, s.decisions)}


def device_main(args: argparse.Namespace) -> int:
    if args.encoder == "torch":
        import torch

        torch.set_num_threads(args.torch_threads)
    encoder = None if args.encoder == "none" else args.encoder
    result = asyncio.run(device_decisions(Path(args.run), args.host, args.port, encoder,
                                          args.decisions))
    Path(args.out).write_text(json.dumps(result))
    return 0


# --- the orchestrator (root namespace) -----------------------------------------------------------


def server_in(link: NetnsLink, run: Path, mode: str, metrics: Path):
    """`pinfactory serve` inside the server namespace (no batching delay: one device)."""
    return policy_server(run, mode, extra=["--host", link.address("server"), "--max-batch", "1",
                                           "--max-delay-ms", "0", "--metrics", str(metrics)],
                         timeout_s=90.0, wrap=lambda cmd: link.exec_in("server", cmd))


def run_device(link: NetnsLink, run: Path, port: int, encoder: str, decisions: int,
               torch_threads: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "device.json"
        cmd = link.exec_in("device", [
            *PYTHON, "-m", "bench.split_latency", "--role", "device", "--run", str(run),
            "--host", link.address("server"), "--port", str(port), "--encoder", encoder,
            "--decisions", str(decisions), "--out", str(out),
            "--torch-threads", str(torch_threads)])
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"device ({encoder}) failed: {proc.stderr.strip()[-2000:]}")
        return json.loads(out.read_text())


def server_compute(metrics: Path, skip: int) -> dict[str, float | None]:
    """Median server compute and preprocess times from the server's JSON-lines metrics."""
    compute, preprocess = [], None
    for line in metrics.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("type") == "batch":
            compute.append(rec["compute_ms"])
        elif rec.get("type") == "summary":
            preprocess = rec.get("preprocess_ms_p50")
    compute = compute[skip:] or compute
    return {"server_compute_ms": statistics.median(compute) if compute else None,
            "server_preprocess_ms": preprocess}


def summarise(raw: dict[str, Any], size: int, mode: str, encoder: str, bw: float,
              server: dict[str, float | None]) -> dict[str, Any]:
    lat = raw["latency_ms"]
    payload = raw["bytes_per_decision"]
    row = {"size": size, "mode": mode, "encoder": encoder, "bandwidth_mbit": bw,
           "decisions": raw["decisions"], "timeouts": raw["timeouts"],
           "latency_ms_median": statistics.median(lat),
           "latency_ms_p95": float(np.percentile(lat, 95)),
           "encode_ms_median": statistics.median(raw["encode_ms"]),
           "payload_bytes": payload,
           "wire_ms_model": payload * 8 / (bw * 1e6) * 1e3, **server}
    return row


def measure(link: NetnsLink, sizes: list[int], bandwidths: list[float], decisions: int,
            decisions_large: int, torch_threads: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for size in sizes:
        run = run_dir(size)
        n = decisions if size <= 84 else decisions_large
        for mode in ("split", "server-only"):
            encoders = DEVICE_ENCODERS if mode == "split" else ("none",)
            with tempfile.TemporaryDirectory() as tmp:
                metrics = Path(tmp) / "metrics.jsonl"
                with server_in(link, run, mode, metrics) as port:
                    for bw in bandwidths:
                        link.shape(bw)
                        for enc in encoders:
                            t0 = time.monotonic()
                            raw = run_device(link, run, port, enc, n, torch_threads)
                            server = server_compute(metrics, WARMUP)
                            rows.append(summarise(raw, size, mode, enc, bw, server))
                            r = rows[-1]
                            print(f"X={size} {mode:11s} {enc:5s} {bw:5.0f} Mb/s: median "
                                  f"{r['latency_ms_median']:8.1f} ms  p95 "
                                  f"{r['latency_ms_p95']:8.1f}  encode "
                                  f"{r['encode_ms_median']:6.2f}  ({time.monotonic() - t0:.0f} s)",
                                  flush=True)
    return rows


# --- analysis and output -----------------------------------------------------------------------


def break_even_mbit(size: int, j_s: float) -> float:
    """Thesis break-even: split wins when B < 32 X^2 (1 - K / (4 * 2^(2n))) / j."""
    return 32 * size**2 * (1 - K / (4 * 2 ** (2 * N_STRIDE2))) / j_s / 1e6


def break_even_exact_mbit(size: int, feature_bytes: float, j_s: float) -> float:
    """The same with the real feature map size (X/8 rounded up): (4 X^2 - map) * 8 / j."""
    return (4 * size**2 - feature_bytes) * 8 / j_s / 1e6


def measured_crossover(split: list[tuple[float, float]],
                       server: list[tuple[float, float]]) -> float | str:
    """Bandwidth where the split and server-only medians cross (log-linear interpolation)."""
    diffs = [(bw, s_only - sp) for (bw, sp), (_, s_only) in zip(split, server, strict=True)]
    for (b0, d0), (b1, d1) in zip(diffs, diffs[1:], strict=False):
        if d0 > 0 >= d1:
            f = d0 / (d0 - d1)
            return math.exp(math.log(b0) + f * (math.log(b1) - math.log(b0)))
    if all(d > 0 for _, d in diffs):
        return f"> {diffs[-1][0]:g} (split faster at every bandwidth)"
    if all(d <= 0 for _, d in diffs):
        return f"< {diffs[0][0]:g} (server-only faster at every bandwidth)"
    return "no single crossover"


def break_even_with_server_mbit(size: int, feature_bytes: float, j_s: float,
                               extra_server_s: float) -> float:
    """Break-even when the server-only pipeline's extra server compute is counted too:
    split wins when B < (4 X^2 - map) * 8 / (j - extra server time); inf if j is smaller."""
    net_cost = j_s - extra_server_s
    return math.inf if net_cost <= 0 else (4 * size**2 - feature_bytes) * 8 / net_cost / 1e6


def _median_server_ms(rows: list[dict[str, Any]]) -> float:
    values = [r["server_compute_ms"] for r in rows if r["server_compute_ms"] is not None]
    return statistics.median(values) if values else 0.0


def _finite(x: float) -> float | str:
    return x if math.isfinite(x) else "none (split faster at any bandwidth)"


def analyse(rows: list[dict[str, Any]], sizes: list[int]) -> list[dict[str, Any]]:
    out = []
    for size in sizes:
        server_rows = [r for r in rows if r["size"] == size and r["mode"] == "server-only"]
        server = sorted((r["bandwidth_mbit"], r["latency_ms_median"]) for r in server_rows)
        for enc in DEVICE_ENCODERS:
            split_rows = [r for r in rows if r["size"] == size and r["encoder"] == enc]
            if not split_rows:
                continue
            split = sorted((r["bandwidth_mbit"], r["latency_ms_median"]) for r in split_rows)
            j = statistics.median(r["encode_ms_median"] for r in split_rows) / 1e3
            fmap = split_rows[0]["payload_bytes"]
            extra_server_ms = _median_server_ms(server_rows) - _median_server_ms(split_rows)
            out.append({"size": size, "encoder": enc, "j_ms": j * 1e3,
                        "feature_bytes": fmap, "frame_bytes": 4 * size**2,
                        "extra_server_ms_server_only": extra_server_ms,
                        "break_even_formula_mbit": break_even_mbit(size, j),
                        "break_even_exact_map_mbit": break_even_exact_mbit(size, fmap, j),
                        "break_even_with_server_mbit": _finite(break_even_with_server_mbit(
                            size, fmap, j, extra_server_ms / 1e3)),
                        "measured_crossover_mbit": measured_crossover(split, server)})
    return out


def latency_table(rows: list[dict[str, Any]], sizes: list[int], bws: list[float]) -> str:
    thesis = {10: (540, 145), 25: (240, 140), 50: (140, 138), 100: (90, 137)}
    headers = ["X", "Mb/s", "server-only ms", "split GL ms", "split torch ms",
               "thesis server-only ms (X=400)", "thesis split ms (X=400)"]
    body = []
    for size in sizes:
        for bw in bws:
            def med(mode: str, enc: str, size: int = size, bw: float = bw) -> str:
                for r in rows:
                    if (r["size"], r["mode"], r["encoder"], r["bandwidth_mbit"]) == \
                            (size, mode, enc, bw):
                        return f"{r['latency_ms_median']:.1f}"
                return "-"
            t = thesis.get(int(bw), ("-", "-")) if size == 400 else ("-", "-")
            body.append([size, f"{bw:g}", med("server-only", "none"), med("split", "gl"),
                         med("split", "torch"), *t])
    return table(headers, body)


def detail_table(rows: list[dict[str, Any]]) -> str:
    headers = ["X", "mode", "device encoder", "Mb/s", "n", "median ms", "p95 ms",
               "device encode ms", "payload B", "payload/B ms", "server compute ms"]
    body = [[r["size"], r["mode"], r["encoder"], f"{r['bandwidth_mbit']:g}", r["decisions"],
             f"{r['latency_ms_median']:.1f}", f"{r['latency_ms_p95']:.1f}",
             f"{r['encode_ms_median']:.2f}", f"{r['payload_bytes']:,.0f}",
             f"{r['wire_ms_model']:.1f}",
             f"{r['server_compute_ms']:.2f}" if r["server_compute_ms"] is not None else "-"]
            for r in rows]
    return table(headers, body)


def _fmt(x: float | str) -> str:
    return f"{x:.1f}" if isinstance(x, float) else x


def break_even_table(analysis: list[dict[str, Any]]) -> str:
    headers = ["X", "device encoder", "measured j ms", "formula B* Mb/s",
               "B* with real map size Mb/s", "extra server ms (server-only)",
               "B* counting server compute Mb/s", "measured crossover Mb/s"]
    body = []
    for a in analysis:
        c = a["measured_crossover_mbit"]
        body.append([a["size"], a["encoder"], f"{a['j_ms']:.2f}",
                     f"{a['break_even_formula_mbit']:.1f}",
                     f"{a['break_even_exact_map_mbit']:.1f}",
                     f"{a['extra_server_ms_server_only']:.2f}",
                     _fmt(a["break_even_with_server_mbit"]),
                     _fmt(c)])
    return table(headers, body)


def plot(rows: list[dict[str, Any]], sizes: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(sizes), figsize=(5.5 * len(sizes), 4), squeeze=False)
    styles = {("server-only", "none"): ("server-only (raw RGBA frame)", "o-"),
              ("split", "gl"): ("split, GL encoder (llvmpipe)", "s-"),
              ("split", "torch"): ("split, torch encoder", "^--")}
    for ax, size in zip(axes[0], sizes, strict=True):
        for (mode, enc), (label, style) in styles.items():
            pts = sorted((r["bandwidth_mbit"], r["latency_ms_median"]) for r in rows
                         if (r["size"], r["mode"], r["encoder"]) == (size, mode, enc))
            if pts:
                ax.plot(*zip(*pts, strict=True), style, label=label)
        if size == 400:
            ax.plot([10, 25, 50, 100], [540, 240, 140, 90], "k:", alpha=0.5,
                    label="thesis server-only (Pi Zero 2 W)")
            ax.plot([10, 25, 50, 100], [145, 140, 138, 137], "k-.", alpha=0.5,
                    label="thesis split (Pi Zero 2 W)")
        ax.set(xscale="log", yscale="log", xlabel="link bandwidth (Mb/s, tbf)",
               ylabel="median decision latency (ms)", title=f"X = {size}, K = {K}")
        ax.set_xticks([10, 25, 50, 100], ["10", "25", "50", "100"])
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    if os.geteuid() != 0 and not args.reanalyse:
        print("split_latency: needs root for network namespaces and tc", file=sys.stderr)
        return 1
    if args.reanalyse:
        saved = json.loads((RESULTS / "split_latency.json").read_text())
        rows, setup = saved["rows"], saved["setup"]
    else:
        t0 = time.monotonic()
        with NetnsLink() as link:
            rows = measure(link, args.sizes, args.bandwidths, args.decisions,
                           args.decisions_large, args.torch_threads)
        setup = {"link": "veth between two network namespaces, tbf on both ends",
                 "tbf": {"burst_bytes": {str(b): burst_bytes(b) for b in args.bandwidths},
                         "latency": "400ms"},
                 "server": "pinfactory serve, max batch 1, max delay 0 ms, 1 torch thread",
                 "device_torch_threads": args.torch_threads, "warmup_decisions": WARMUP,
                 "k": K, "stride2_stages": N_STRIDE2, "wall_s": time.monotonic() - t0}
    analysis = analyse(rows, args.sizes)
    write_result("split_latency", {"setup": setup, "rows": rows, "break_even": analysis})
    plot(rows, args.sizes, RESULTS / "split_latency.png")
    md = ["## Decision latency vs bandwidth (median)", "",
          latency_table(rows, args.sizes, args.bandwidths), "",
          "## Break-even bandwidth", "", break_even_table(analysis), "",
          "## Detail", "", detail_table(rows), "",
          f"Machine: {machine()}", ""]
    (RESULTS / "split_latency.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--decisions", type=int, default=200, help="decisions per setting, X <= 84")
    p.add_argument("--decisions-large", type=int, default=100,
                   help="decisions per setting for larger X")
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    p.add_argument("--bandwidths", type=float, nargs="+", default=list(BANDWIDTHS))
    p.add_argument("--reanalyse", action="store_true",
                   help="rebuild tables and plot from the saved JSON without measuring")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="device torch threads (default 1: 2 oversubscribe a shared machine)")
    # the device side, started by the orchestrator inside the device namespace
    p.add_argument("--role", choices=("main", "device"), default="main", help=argparse.SUPPRESS)
    p.add_argument("--run", help=argparse.SUPPRESS)
    p.add_argument("--host", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--encoder", default="gl", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    return p.parse_args(argv)


if __name__ == "__main__":
    ns = parse_args()
    sys.exit(device_main(ns) if ns.role == "device" else main(ns))
