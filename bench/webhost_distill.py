"""A first MiniConv pixel policy on a real page: click-test, distilled from the DOM teacher.

The scripted DOM-reading teacher labels BrowserEnv observations (the captured task area,
84x84 through the device's area-filter preprocess) with where it would click; a MiniConv
encoder (``miniconv-4``, one frame) with a spatial-softmax head is fitted to those points by
regression (behaviour cloning: each click-test episode is one decision, so DAgger's later
rounds visit nothing new); then the student plays fresh episodes in BrowserEnv, its clicks
going through HID like the teacher's. Prints teacher and student success on the same seeds.

    .venv/bin/python -m bench.webhost_distill [--task click-test] [--train 600] [--eval 100]
        [--epochs 30] [--data cache.npz]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from bench.common import RESULTS, table, write_result
from shaders.spec import get_preset
from trainer.miniconv import MiniConvEncoder
from trainer.webhost.browser_env import BrowserEnv
from trainer.webhost.scripted import ScriptedPolicy

SIZE = 84


class Student(nn.Module):
    """MiniConv encoder (the device part) + a spatial-softmax head: a 1x1 projection of the
    encoder's K x H' x W' map to one logit per cell, softmax over the cells, and the expected
    cell position as the click point in -1..1. The encoder reads the inverted frame."""

    def __init__(self, sharpness: float = 10.0) -> None:
        super().__init__()
        spec = dataclasses.replace(get_preset("miniconv-4"), frame_stack=1, height=SIZE,
                                   width=SIZE)
        self.encoder = MiniConvEncoder(spec)
        k, h, w = spec.output_shape
        self.logit = nn.Conv2d(k, 1, 1)
        self.sharpness = sharpness
        gy, gx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w),
                                indexing="ij")
        self.register_buffer("gx", gx.flatten())
        self.register_buffer("gy", gy.flatten())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # the page is mostly white: on 1 - x the first layer starts inside its [0, 1] store
        # range, where the clamp passes gradients; a conv of 1 - x is a conv of x with the
        # weights negated and their sum added to the bias, so it folds into the exported layer
        features = self.encoder(1.0 - obs.permute(0, 3, 1, 2).float() / 255.0)
        p = torch.softmax(self.logit(features).flatten(1) * self.sharpness, dim=1)
        return torch.stack([(p * self.gx).sum(1), (p * self.gy).sum(1)], 1)


def collect(env: BrowserEnv, teacher: ScriptedPolicy, seeds: range
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """Observations after reset, the teacher's click points, and the teacher's success."""
    obs_list, targets, wins = [], [], 0
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        teacher.reset()
        action = teacher.act(info)
        obs_list.append(obs)
        targets.append(action[:2])
        _, reward, *_ = env.step(action)
        wins += reward > 0
    return np.stack(obs_list), np.stack(targets).astype(np.float32), wins / len(seeds)


def evaluate(env: BrowserEnv, student: Student, seeds: range) -> float:
    wins = 0
    with torch.no_grad():
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            xy = student(torch.from_numpy(obs[None])).numpy()[0]
            _, reward, *_ = env.step(np.array([xy[0], xy[1], 1.0], np.float32))
            wins += reward > 0
    return wins / len(seeds)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="click-test")
    p.add_argument("--train", type=int, default=600, help="teacher-labelled episodes")
    p.add_argument("--eval", type=int, default=100, help="evaluation episodes (fresh seeds)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", help="keep the teacher-labelled episodes in this .npz (and reuse "
                                  "them when it exists)")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    env = BrowserEnv(args.task, obs_size=(SIZE, SIZE), filter="area", action="absolute")
    try:
        teacher = ScriptedPolicy(env)
        t0 = time.perf_counter()
        if args.data and Path(args.data).exists():
            saved = np.load(args.data)
            obs, targets, teacher_train = saved["obs"], saved["targets"], float(saved["success"])
        else:
            obs, targets, teacher_train = collect(env, teacher, range(args.train))
            if args.data:
                np.savez_compressed(args.data, obs=obs, targets=targets, success=teacher_train)
        t_collect = time.perf_counter() - t0
        student = Student()
        opt = torch.optim.Adam(student.parameters(), lr=3e-3)
        x, y = torch.from_numpy(obs), torch.from_numpy(targets)
        t0 = time.perf_counter()
        for epoch in range(args.epochs):
            perm = torch.randperm(len(x))
            total = 0.0
            for i in range(0, len(x), 64):
                idx = perm[i:i + 64]
                loss = nn.functional.mse_loss(student(x[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            if epoch % 10 == 9 or epoch == args.epochs - 1:
                print(f"epoch {epoch + 1}: mse {total / len(x):.4f}", flush=True)
        t_fit = time.perf_counter() - t0
        eval_seeds = range(10_000, 10_000 + args.eval)
        student_success = evaluate(env, student, eval_seeds)
        _, _, teacher_success = collect(env, teacher, eval_seeds)
    finally:
        env.close()
    rows = [[args.task, f"{teacher_success:.0%}", f"{student_success:.0%}", args.train,
             round(t_collect, 1), round(t_fit, 1)]]
    md = table(["task", "teacher success (HID)", "MiniConv student success (HID)",
                "train episodes", "collect s", "fit s"], rows)
    print(md)
    (RESULTS / f"webhost_distill_{args.task}.md").write_text(md + "\n")
    path = write_result(f"webhost_distill_{args.task}", {
        "config": vars(args), "teacher_success": teacher_success,
        "student_success": student_success, "teacher_train_success": teacher_train,
        "collect_s": t_collect, "fit_s": t_fit})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
