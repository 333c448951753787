"""Encoder benchmark: forward throughput (torch CPU vs the numpy reference) and a small learning
comparison of miniconv-4, miniconv-16 and NatureCNN (like the thesis's Tables 7.2-7.4).

    .venv/bin/python -m bench.encoders [--throughput-only] [--cartpole-steps N] [--pendulum-steps N]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from bench.common import RESULTS, median_seconds, table, write_result
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights
from trainer.extractor import nature_cnn_macs
from trainer.miniconv import MiniConvEncoder

LEARNING_ROWS = RESULTS / "encoders_learning.jsonl"


def throughput(repeats: int) -> list[dict]:
    import gymnasium as gym
    from stable_baselines3.common.torch_layers import NatureCNN

    rows = []
    rng = np.random.default_rng(0)
    for size in (84, 400):
        obs = rng.integers(0, 256, (size, size, 9), np.uint8)
        x = torch.from_numpy(obs).permute(2, 0, 1)[None].float() / 255.0
        for preset in ("miniconv-4", "miniconv-16"):
            spec = get_preset(preset).with_input(size, size)
            weights = random_weights(spec, rng)
            enc = MiniConvEncoder(spec).eval()
            enc.load_weights(weights)
            ref = NumpyExecutor(spec, weights)
            with torch.no_grad():
                t_torch = median_seconds(lambda e=enc, v=x: e.encode_uint8(v), repeats)
            t_numpy = median_seconds(lambda r=ref, o=obs: r.encode_stack(o), repeats)
            rows.append({"encoder": preset, "input": f"{size}x{size}x9", "macs": spec.macs,
                         "torch_fps": 1 / t_torch, "numpy_fps": 1 / t_numpy,
                         "numpy_over_torch": t_torch / t_numpy})
        space = gym.spaces.Box(0, 255, (9, size, size), np.uint8)
        cnn = NatureCNN(space, features_dim=512).eval()
        with torch.no_grad():
            t_cnn = median_seconds(lambda c=cnn, v=x: c(v), repeats)
        rows.append({"encoder": "nature-cnn (torch, +linear)", "input": f"{size}x{size}x9",
                     "macs": nature_cnn_macs((9, size, size)), "torch_fps": 1 / t_cnn,
                     "numpy_fps": None, "numpy_over_torch": None})
    return rows


def learning(task: str, algo: str, steps: int, seed: int) -> list[dict]:
    from stable_baselines3.common.callbacks import BaseCallback

    from trainer.training import TrainConfig, build_model

    class Returns(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.returns: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.returns.append(float(info["episode"]["r"]))
            return True

    rows = []
    for encoder in ("miniconv-4", "miniconv-16", "nature-cnn"):
        cfg = TrainConfig(algo=algo, task=task, encoder=encoder, steps=steps, seed=seed,
                          out=str(RESULTS / "runs" / f"{task}-{encoder}"), tensorboard=False,
                          progress=False, buffer_size=min(steps, 30_000))
        model = build_model(cfg)
        cb = Returns()
        t0 = time.perf_counter()
        model.learn(steps, callback=cb)
        elapsed = time.perf_counter() - t0
        r = cb.returns or [float("nan")]
        final = float(np.mean(r[-max(1, min(20, len(r) // 5)):]))
        macs = get_preset(encoder).macs if encoder != "nature-cnn" else nature_cnn_macs((9, 84, 84))
        rows.append({"task": task, "algo": algo, "encoder": encoder, "steps": steps,
                     "episodes": len(cb.returns), "best": float(np.max(r)), "final": final,
                     "mean": float(np.mean(r)), "encoder_macs": macs, "seconds": elapsed})
        print(json.dumps(rows[-1]), flush=True)
        with LEARNING_ROWS.open("a") as f:  # each finished run survives an interrupted bench
            f.write(json.dumps(rows[-1]) + "\n")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--throughput-only", action="store_true")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--cartpole-steps", type=int, default=40_000)
    p.add_argument("--pendulum-steps", type=int, default=8_000)
    p.add_argument("--pendulum-algo", default="sac")
    p.add_argument("--tasks", nargs="+", default=["cartpole", "pendulum"],
                   choices=["cartpole", "pendulum"], help="learning tasks to run")
    p.add_argument("--report", action="store_true",
                   help="no training: tabulate the runs recorded in encoders_learning.jsonl")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    thr = throughput(args.repeats)
    print(table(["encoder", "input", "MACs", "torch fps", "numpy fps", "numpy/torch"],
                [[r["encoder"], r["input"], f"{r['macs']:,}", r["torch_fps"],
                  r["numpy_fps"] if r["numpy_fps"] else "-",
                  f"{r['numpy_over_torch']:.2f}" if r["numpy_over_torch"] else "-"]
                 for r in thr]))
    result: dict = {"throughput": thr, "torch_threads": args.threads}
    if not args.throughput_only:
        if not args.report:
            if "cartpole" in args.tasks:
                learning("cartpole", "ppo", args.cartpole_steps, args.seed)
            if "pendulum" in args.tasks:
                learning("pendulum", args.pendulum_algo, args.pendulum_steps, args.seed)
        # The latest run of each (task, encoder) recorded so far.
        latest = {}
        for line in LEARNING_ROWS.read_text().splitlines():
            row = json.loads(line)
            latest[(row["task"], row["encoder"])] = row
        learn = list(latest.values())
        result["learning"] = learn
        print(table(["task", "algo", "encoder", "steps", "episodes", "best", "final", "mean",
                     "encoder MACs", "minutes"],
                    [[r["task"], r["algo"], r["encoder"], r["steps"], r["episodes"], r["best"],
                      r["final"], r["mean"], f"{r['encoder_macs']:,}", r["seconds"] / 60]
                     for r in learn]))
        _plot(learn)
    print(f"wrote {write_result('encoders', result)}")


def _plot(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.5))
    for ax, task in zip(np.atleast_1d(axes), tasks, strict=True):
        sub = [r for r in rows if r["task"] == task]
        xs = np.arange(len(sub))
        for offset, key in ((-0.25, "best"), (0.0, "final"), (0.25, "mean")):
            ax.bar(xs + offset, [r[key] for r in sub], width=0.25, label=key)
        ax.set_xticks(xs, [r["encoder"] for r in sub])
        ax.set_title(f"pixel {task} ({sub[0]['algo'].upper()}, {sub[0]['steps']} steps)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "encoders.png", dpi=120)


if __name__ == "__main__":
    main()
