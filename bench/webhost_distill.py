"""A first MiniConv pixel policy on a real page: click-test, distilled from the DOM teacher.

The scripted DOM-reading teacher labels BrowserEnv observations (the captured task area,
84x84 through the device's area-filter preprocess) with where it would click; a MiniConv
encoder (``miniconv-4``, one frame) with a spatial-softmax head is fitted to those points by
regression (behaviour cloning: each click-test episode is one decision, so DAgger's later
rounds visit nothing new); then the student plays fresh episodes in BrowserEnv, its clicks
going through HID like the teacher's. Prints teacher and student success on the same seeds.

    .venv/bin/python -m bench.webhost_distill [--task click-test] [--train 600] [--eval 100]
        [--epochs 30] [--tune-epochs 10] [--data cache.npz] [--save RUN]
        [--skip-eval]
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
from trainer.webhost.page import TASK_HEIGHT, TASK_WIDTH
from trainer.webhost.scripted import ScriptedPolicy
from trainer.webhost.student import SpatialSoftmaxHead, fold_inversion, save_student_run

SIZE = 84


class Student(nn.Module):
    """MiniConv encoder (the device part) + a spatial-softmax head
    (`trainer.webhost.student.SpatialSoftmaxHead`: the expected cell position as the click
    point in -1..1). The encoder first reads the inverted frame 1 - x: the page is mostly
    white, and a layer over 1 - x starts inside its [0, 1] store range, where the clamp passes
    gradients. `fold` then makes it read the raw frame (`fold_inversion`), exact but for the
    map's last row and column ('same' padding pads x, not 1 - x, with zeros), which a short
    fine-tune on the raw frame repairs; what is saved is that raw-frame encoder."""

    def __init__(self, sharpness: float = 10.0) -> None:
        super().__init__()
        spec = dataclasses.replace(get_preset("miniconv-4"), frame_stack=1, height=SIZE,
                                   width=SIZE)
        self.encoder = MiniConvEncoder(spec)
        self.head = SpatialSoftmaxHead(spec.output_shape, sharpness)
        self.inverted = True

    def fold(self) -> None:
        """From now on read the raw frame, with the first layer folded."""
        if self.inverted:
            fold_inversion(self.encoder)
            self.inverted = False

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.permute(0, 3, 1, 2).float() / 255.0
        return self.head(self.encoder(1.0 - x if self.inverted else x))


def fit(student: Student, x: torch.Tensor, y: torch.Tensor, epochs: int, lr: float,
        label: str) -> None:
    """Regress the student's click points on the teacher's (Adam, batches of 64)."""
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    for epoch in range(epochs):
        perm = torch.randperm(len(x))
        total = 0.0
        for i in range(0, len(x), 64):
            idx = perm[i:i + 64]
            loss = nn.functional.mse_loss(student(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        if epoch % 10 == 9 or epoch == epochs - 1:
            print(f"{label} epoch {epoch + 1}: mse {total / len(x):.4f}", flush=True)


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


def save(env: BrowserEnv, student: Student, out: str, task: str) -> Path:
    """Write ``student`` as a training run for hosts shaped like ``env``'s."""
    return save_student_run(student.encoder, student.head, out, preprocess=env.preprocess,
                            origin=env.origin, screen=env.screen,
                            task_size=(TASK_WIDTH, TASK_HEIGHT), task=task)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="click-test")
    p.add_argument("--train", type=int, default=600, help="teacher-labelled episodes")
    p.add_argument("--eval", type=int, default=100, help="evaluation episodes (fresh seeds)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--tune-epochs", type=int, default=10,
                   help="epochs on the raw frame after folding the inversion")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", help="keep the teacher-labelled episodes in this .npz (and reuse "
                                  "them when it exists)")
    p.add_argument("--save", metavar="RUN", help="also write the student as a training run "
                                                  "(`pinfactory export` / `serve` take it)")
    p.add_argument("--skip-eval", action="store_true", help="fit (and --save) only")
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
        x, y = torch.from_numpy(obs), torch.from_numpy(targets)
        t0 = time.perf_counter()
        fit(student, x, y, args.epochs, 3e-3, "inverted frame")
        student.fold()
        fit(student, x, y, args.tune_epochs, 1e-3, "raw frame (folded)")
        t_fit = time.perf_counter() - t0
        if args.save:
            save(env, student, args.save, args.task)
        if args.skip_eval:
            return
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
