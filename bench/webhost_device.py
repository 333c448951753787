"""A distilled MiniWoB++ student played through the device, beside the same student in BrowserEnv.

The host is `trainer.hosts.webhost.WebHost` (what `pinfactory webhost run` runs); the head is
`pinfactory serve RUN`; the device is `pinfactory device run` with ``[capture] type = "x11"`` on
the host's display (cropped to the task area), the encoder on the GL executor from the bundle
`pinfactory export RUN` wrote, and the HID sink writing absolute-mouse reports (``mapping =
"absolute"``, ``button = "click"``) to the host's gadget node. Each episode: BrowserEnv's reset
for the seed (the page seeded, the pointer parked, the frame painted), then one `device run
--decisions 1` per decision until the page's episode is done, at most ``--decisions`` of them
(the run's own count, 1 for one-click tasks; between two, the bench waits until the page saw
the click's mouse-up and painted); the page's reward decides. BrowserEnv plays the same seeds
with the same network in-process, as many clicks at most. Also: GL vs torch parity of the
encoder on the episodes' first frames, and a steady-state latency run (one `device run` of
many decisions with ``--metrics``).

    .venv/bin/python -m bench.webhost_device --run RUN [--task click-test] [--episodes 30]
        [--decisions 0] [--latency-decisions 50]

RUN is a student run (`pinfactory webhost train --out RUN`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.utils import seeding

from bench.common import RESULTS, table, write_result
from device.run_command import open_capture
from trainer.hosts.webhost.browser_env import BrowserEnv
from trainer.hosts.webhost.device_config import device_config, device_run, play_device
from trainer.hosts.webhost.web_host import WebHost
from trainer.library.parity import compare, torch_encode
from trainer.library.serve.heads import PolicyHead
from trainer.library.serve.launcher import ServerProcess, serve_command

CLI = [sys.executable, "-m", "device.command_line"]


def play_browser_env(env: BrowserEnv, net: Any, seed: int, decisions: int
                     ) -> tuple[bool, np.ndarray]:
    """One episode of ``net`` in BrowserEnv, at most ``decisions`` clicks; (won, first obs)."""
    obs, _ = env.reset(seed=seed)
    first, reward = obs, 0.0
    for _ in range(decisions):
        with torch.no_grad():
            x = torch.from_numpy(obs[None]).permute(0, 3, 1, 2).float() / 255.0
            xy = net(x).numpy()[0]
        obs, reward, terminated, truncated, _ = env.step(np.array([xy[0], xy[1], 1.0],
                                                                  np.float32))
        if terminated or truncated:
            break
    return bool(reward > 0), first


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
    decisions = args.decisions or int(saved.get("decisions", 1))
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
                won, first = play_browser_env(env, net, seed, decisions)
                env_wins.append(won)
                frames.append(first)
                if len(screens) < args.parity_frames:
                    env.reset(seed=seed)  # the first frame again, on the screen
                    screens.append(asyncio.run(source.next_frame()).pixels)
            source.close()
            parity = gl_parity(net.encoder, bundle, np.stack(frames[:len(screens)]), screens)
            ready = host.ready()
            with ServerProcess(serve_command("heads", run, "--port", "0"),
                               timeout_s=120) as server:
                cfg = work / "device.toml"
                cfg.write_text(device_config(ready, bundle, server.port, executor="gl",
                                             deadline_ms=args.deadline_ms))
                dev_wins, latency, wall, clicks = [], [], [], []
                for seed in seeds:
                    won, lat, secs = play_device(env, cfg, seed, decisions)
                    dev_wins.append(won)
                    latency += lat
                    wall += secs
                    clicks.append(len(secs))
                env.reset(seed=seeds[0])
                metrics = work / "metrics.jsonl"
                steady = device_run(cfg, args.latency_decisions, metrics)
                records = [json.loads(line) for line in metrics.read_text().splitlines()
                           if line.strip()]
        finally:
            env.close()
    first_seed_ep = int(seeding.np_random(seeds[0])[0].integers(0, 2**31 - 1))
    return {
        "task": args.task, "episodes": args.episodes, "decisions_at_most": decisions,
        "device_decisions_per_episode_mean": round(float(np.mean(clicks)), 2),
        "seeds": [seeds[0], seeds[-1]],
        "page_seed_of_first": first_seed_ep,
        "browser_env_success": float(np.mean(env_wins)),
        "device_success": float(np.mean(dev_wins)),
        "device_decision_latency_ms": {"p50": pct(latency, 50), "p95": pct(latency, 95),
                                       "runs": len(latency),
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
        "browser_env_failed_seeds": [s for s, w in zip(seeds, env_wins, strict=True) if not w],
        "device_failed_seeds": [s for s, w in zip(seeds, dev_wins, strict=True) if not w],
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


def write_summary() -> Path:
    """``webhost_device.md``: one row per task from every ``webhost_device_<task>.json`` this
    bench wrote (those with ``decisions_at_most``), BrowserEnv beside the device."""
    rows = []
    for path in sorted(RESULTS.glob("webhost_device_*.json")):
        r = json.loads(path.read_text())
        if "decisions_at_most" not in r:
            continue
        lat, steady, par = (r["device_decision_latency_ms"], r["steady_latency_ms"],
                            r["parity"])
        rows.append([r["task"], r["decisions_at_most"], r["episodes"],
                     f"{r['browser_env_success']:.0%}", f"{r['device_success']:.0%}",
                     f"{r['agree']}/{r['episodes']}", f"{lat['p50']} / {lat['p95']}",
                     f"{steady['p50']:.1f} / {steady['p95']:.1f}",
                     "; ".join(f"{par[k]['exact_fraction'] * 100:.3f}% / "
                               f"{par[k]['max_difference']}" for k in ("observations",
                                                                      "screens"))])
    md = table(["task", "decisions at most", "episodes", "BrowserEnv success",
                "device success", "same outcome", "decision ms p50 / p95 (1-decision runs)",
                "decision ms p50 / p95 (50-decision run)",
                "GL vs torch exact / max diff (observations; x11 screens)"], rows)
    out = RESULTS / "webhost_device.md"
    out.write_text(md + "\n")
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True,
                   help="the student run (pinfactory webhost train --out RUN)")
    p.add_argument("--task", default="click-test")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--first-seed", type=int, default=10_000)
    p.add_argument("--decisions", type=int, default=0,
                   help="decisions per episode at most (0: the run's own, else 1)")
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
    print(f"wrote {write_summary()}")


if __name__ == "__main__":
    main()
