"""A distilled MiniWoB++ student played through the device, beside the same student in BrowserEnv.

The host is `trainer.webhost.WebHost` (what `pinfactory webhost run` runs); the head is
`pinfactory serve RUN`; the device is `pinfactory device run` with ``[capture] type = "x11"`` on
the host's display (cropped to the task area), the encoder on the GL executor from the bundle
`pinfactory export RUN` wrote, and the HID sink writing absolute-mouse reports (``mapping =
"absolute"``, ``button = "click"``) to the host's gadget node. Each episode: BrowserEnv's reset
for the seed (the page seeded, the pointer parked, the frame painted), then one `device run
--decisions 1`; the page's reward decides. BrowserEnv plays the same seeds with the same
network in-process. Also: GL vs torch parity of the encoder on the episodes' frames, and a
steady-state latency run (one `device run` of many decisions with ``--metrics``).

    .venv/bin/python -m bench.webhost_device --run RUN [--task click-test] [--episodes 30]
        [--latency-decisions 50]

RUN is a student run (`python -m bench.webhost_distill --save RUN`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.utils import seeding

from bench.common import RESULTS, table, write_result
from device.run_command import open_capture
from trainer.parity import compare, torch_encode
from trainer.serve.heads import PolicyHead
from trainer.serve.launcher import ServerProcess, serve_command
from trainer.webhost.browser_env import BrowserEnv
from trainer.webhost.deploy import device_config
from trainer.webhost.host import WebHost

CLI = [sys.executable, "-m", "trainer.cli"]


def device_run(cfg: Path, decisions: int, metrics: Path | None = None) -> dict[str, Any]:
    """`pinfactory device run` for ``decisions``; its final JSON summary."""
    extra = ["--metrics", str(metrics)] if metrics else []
    done = subprocess.run([*CLI, "device", "run", "--config", str(cfg), "--decisions",
                           str(decisions), *extra], capture_output=True, text=True,
                          timeout=120)
    if done.returncode != 0:
        raise RuntimeError(f"device run failed ({done.returncode}): {done.stderr[-1500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def wait_done(env: BrowserEnv, timeout_s: float = 3.0) -> dict[str, Any]:
    """The page's state once its episode is done (or ``timeout_s`` passed)."""
    page = env.host.page
    deadline = time.monotonic() + timeout_s
    state = page.state()
    while not state.get("done") and time.monotonic() < deadline:
        time.sleep(0.02)
        state = page.state()
    return state


def pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


def run_task(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    run = Path(args.run)
    saved = json.loads((run / "train.json").read_text())
    head = PolicyHead.load(run)
    net = head.extractor.eval()
    bundle = work / "bundle"
    subprocess.run([*CLI, "export", str(run), "--profile", args.profile, "--out", str(bundle)],
                   check=True, timeout=120, capture_output=True)
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    with WebHost(args.task) as host:
        env = BrowserEnv(args.task, host=host, obs_size=(net.spec.height, net.spec.width),
                         filter=head.preprocess.filter, action="absolute")
        try:
            if [*env.origin] != saved.get("origin") or [*env.screen] != saved.get("screen"):
                raise ValueError(f"run {run}: made for origin {saved.get('origin')} on "
                                 f"{saved.get('screen')}, the host has {env.origin} on "
                                 f"{env.screen}")
            # the same network in BrowserEnv (task-area coordinates: the head's x, y)
            env_wins, frames, screens = [], [], []
            source = open_capture("x11", display=host.display)
            for seed in seeds:
                obs, _ = env.reset(seed=seed)
                frames.append(obs)
                if len(screens) < args.parity_frames:
                    screens.append(asyncio.run(source.next_frame()).pixels)
                with torch.no_grad():
                    x = torch.from_numpy(obs[None]).permute(0, 3, 1, 2).float() / 255.0
                    xy = net(x).numpy()[0]
                _, reward, *_ = env.step(np.array([xy[0], xy[1], 1.0], np.float32))
                env_wins.append(bool(reward > 0))
            source.close()
            parity = gl_parity(net.encoder, bundle, np.stack(frames[:len(screens)]), screens)
            ready = host.ready()
            with ServerProcess(serve_command("heads", run, "--port", "0"),
                               timeout_s=120) as server:
                cfg = work / "device.toml"
                cfg.write_text(device_config(ready, bundle, server.port, executor="gl",
                                             deadline_ms=args.deadline_ms))
                dev_wins, latency, wall = [], [], []
                for seed in seeds:
                    env.reset(seed=seed)  # the page seeded as BrowserEnv seeds it
                    t0 = time.perf_counter()
                    summary = device_run(cfg, 1)
                    wall.append(time.perf_counter() - t0)
                    state = wait_done(env)
                    dev_wins.append(bool(state.get("done") and (state.get("reward") or 0) > 0))
                    if summary.get("latency_ms_p50") is not None:
                        latency.append(summary["latency_ms_p50"])
                env.reset(seed=seeds[0])
                metrics = work / "metrics.jsonl"
                steady = device_run(cfg, args.latency_decisions, metrics)
                records = [json.loads(line) for line in metrics.read_text().splitlines()
                           if line.strip()]
        finally:
            env.close()
    first_seed_ep = int(seeding.np_random(seeds[0])[0].integers(0, 2**31 - 1))
    return {
        "task": args.task, "episodes": args.episodes, "seeds": [seeds[0], seeds[-1]],
        "page_seed_of_first": first_seed_ep,
        "browser_env_success": float(np.mean(env_wins)),
        "device_success": float(np.mean(dev_wins)),
        "device_decision_latency_ms": {"p50": pct(latency, 50), "p95": pct(latency, 95),
                                       "source": "device run summary, 1 decision per run"},
        "device_run_wall_s_median": round(float(np.median(wall)), 2),
        "steady_latency_ms": {"p50": steady.get("latency_ms_p50"),
                              "p95": steady.get("latency_ms_p95"),
                              "decisions": steady.get("decisions"),
                              "timeouts": steady.get("timeouts"),
                              "encode_ms_median": steady.get("encode_ms_median"),
                              "metrics_records": len(records)},
        "parity": parity, "executor": "gl", "profile": args.profile,
        "agree": int(sum(a == b for a, b in zip(env_wins, dev_wins, strict=True))),
    }


def gl_parity(encoder: Any, bundle: Path, frames: np.ndarray,
              screens: list[np.ndarray]) -> dict[str, Any]:
    """The GL executor's feature maps against torch's (eval mode) on BrowserEnv's
    observations ``frames``: of the same observations (``encode_stack``), and of the whole
    screens the device's x11 source grabbed at the same moments (``push_frame``: the bundle's
    crop and filter on the GPU)."""
    from device.executors import open_bundle_executor

    gl = open_bundle_executor(bundle, "gl")
    try:
        stacks = np.stack([gl.encode_stack(f) for f in frames])
        pushed = np.stack([np.asarray(gl.push_frame(s)).reshape(stacks.shape[1:])
                           for s in screens])
    finally:
        gl.close()
    ours = torch_encode(encoder, frames)
    out = {}
    for name, theirs in (("observations", stacks), ("screens", pushed)):
        p = compare(ours, theirs)
        out[name] = {"frames": len(frames), "elements": p.elements,
                     "exact_fraction": round(p.exact_fraction, 6),
                     "max_difference": p.max_difference, "ok": p.ok()}
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="the student run (webhost_distill --save)")
    p.add_argument("--task", default="click-test")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--first-seed", type=int, default=10_000)
    p.add_argument("--latency-decisions", type=int, default=50)
    p.add_argument("--parity-frames", type=int, default=20)
    p.add_argument("--deadline-ms", type=float, default=2000.0)
    p.add_argument("--profile", default="llvmpipe")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="webhost-device-") as work:
        result = run_task(args, Path(work))
    lat, steady, par = (result["device_decision_latency_ms"], result["steady_latency_ms"],
                        result["parity"])
    rows = [[result["task"], result["episodes"], f"{result['browser_env_success']:.0%}",
             f"{result['device_success']:.0%}", lat["p50"], lat["p95"], steady["p50"],
             steady["p95"], *(f"{par[k]['exact_fraction'] * 100:.3f}% / {par[k]['max_difference']}"
                              for k in ("observations", "screens"))]]
    md = table(["task", "episodes", "BrowserEnv success", "device success",
                "decision ms p50 (per episode)", "p95", "steady ms p50", "steady ms p95",
                "GL vs torch, observations: exact / max diff",
                "GL vs torch, x11 screens: exact / max diff"], rows)
    print(md)
    name = f"webhost_device_{args.task}"
    (RESULTS / f"{name}.md").write_text(md + "\n")
    print(f"wrote {write_result(name, {'config': vars(args), **result})}")


if __name__ == "__main__":
    main()
