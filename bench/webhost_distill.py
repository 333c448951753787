"""MiniConv pixel policies on real pages, distilled from the DOM teacher.

The scripted DOM-reading teacher labels BrowserEnv observations (the captured task area,
84x84 or ``--size`` through the device's area-filter preprocess) with where it clicks; a
MiniConv encoder (``miniconv-4`` or ``--preset``, one frame) with a spatial-softmax head is
fitted to those points by regression (behaviour cloning). Tasks of several clicks
(``--decisions``, e.g. 2 for click-collapsible-nodelay: expand, then submit) label the frame
before each of the teacher's clicks. Then the student plays fresh episodes in BrowserEnv, its
clicks going through HID like the teacher's. Prints teacher and student success on the same
seeds.

    .venv/bin/python -m bench.webhost_distill [--task click-test] [--train 600] [--eval 100]
        [--epochs 40] [--size 84x84] [--decisions 1] [--modes 1] [--preset miniconv-4]
        [--data cache.npz] [--save RUN]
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
from torch.func import functional_call

from bench.common import RESULTS, table, write_result
from shaders.spec import get_preset
from trainer.miniconv import MiniConvEncoder
from trainer.webhost.browser_env import BrowserEnv
from trainer.webhost.page import TASK_HEIGHT, TASK_WIDTH
from trainer.webhost.scripted import ScriptedPolicy
from trainer.webhost.student import SpatialSoftmaxHead, folded, save_student_run

SIZE = 84


class Student(nn.Module):
    """MiniConv encoder (the device part) + a spatial-softmax head
    (`trainer.webhost.student.SpatialSoftmaxHead`: the expected cell position as the click
    point in -1..1), always computing what the device will compute on the raw frame.

    The first conv is trained in the inverted frame's terms: its parameters are a layer over
    1 - x (the page is mostly white, so such a layer starts inside its [0, 1] store range,
    where the clamp passes gradients), and the encoder runs on the raw frame with that layer
    folded (`trainer.webhost.student.folded`), which is exactly the layer over 1 - x padded
    with ones. There is nothing to repair after training: `sync` writes the folded layer into
    the encoder that is saved."""

    def __init__(self, size: tuple[int, int] = (SIZE, SIZE), sharpness: float = 10.0,
                 modes: int = 1, preset: str = "miniconv-4") -> None:
        super().__init__()
        spec = dataclasses.replace(get_preset(preset), frame_stack=1, height=size[0],
                                   width=size[1])
        self.encoder = MiniConvEncoder(spec)
        self.head = SpatialSoftmaxHead(spec.output_shape, sharpness, modes)
        conv = self.encoder.layers[0].conv
        self.inv_weight = nn.Parameter(conv.weight.detach().clone())
        self.inv_bias = nn.Parameter(conv.bias.detach().clone())
        conv.weight.requires_grad_(False)
        conv.bias.requires_grad_(False)

    def first_layer(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The raw-frame (weight, bias) of the first conv."""
        return folded(self.inv_weight, self.inv_bias, self.encoder.layers[0].input_channels)

    def sync(self) -> None:
        """Write the folded first layer into the encoder (before saving it)."""
        conv = self.encoder.layers[0].conv
        with torch.no_grad():
            w, b = self.first_layer()
            conv.weight.copy_(w)
            conv.bias.copy_(b)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.permute(0, 3, 1, 2).float() / 255.0
        w, b = self.first_layer()
        features = functional_call(self.encoder, {"layers.0.conv.weight": w,
                                                  "layers.0.conv.bias": b}, (x,))
        return self.head(features)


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


def collect(env: BrowserEnv, teacher: ScriptedPolicy, seeds: range, decisions: int = 1
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """The observation before each of the teacher's clicks, its click points, and the
    teacher's success, playing each seed for at most ``decisions`` actions."""
    obs_list, targets, wins = [], [], 0
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        teacher.reset()
        for _ in range(decisions):
            action = teacher.act(info)
            if action[2] > 0:
                obs_list.append(obs)
                targets.append(action[:2])
            obs, reward, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        wins += reward > 0
    return np.stack(obs_list), np.stack(targets).astype(np.float32), wins / len(seeds)


def act(net: nn.Module, obs: np.ndarray) -> np.ndarray:
    """``net``'s click at the point it reads from ``obs`` (one (H, W, 3) uint8 frame)."""
    with torch.no_grad():
        xy = net(torch.from_numpy(obs[None])).numpy()[0]
    return np.array([xy[0], xy[1], 1.0], np.float32)


def evaluate(env: BrowserEnv, student: Student, seeds: range, decisions: int = 1) -> float:
    """The student's success, each seed played for at most ``decisions`` clicks."""
    wins = 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        for _ in range(decisions):
            obs, reward, terminated, truncated, _ = env.step(act(student, obs))
            if terminated or truncated:
                break
        wins += reward > 0
    return wins / len(seeds)


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` -> (H, W): 16..210 by 16..160 (at most the task area's own size)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size = {text!r}: expected HxW, e.g. 84x84") from None
    if not (16 <= h <= TASK_HEIGHT and 16 <= w <= TASK_WIDTH):
        raise argparse.ArgumentTypeError(f"size = {text!r}: height must be in 16..{TASK_HEIGHT}"
                                         f", width in 16..{TASK_WIDTH}")
    return h, w


def save(env: BrowserEnv, student: Student, out: str, task: str, decisions: int) -> Path:
    """Write ``student`` as a training run for hosts shaped like ``env``'s (``decisions``:
    the clicks per episode it plays, which `bench.webhost_device` reads)."""
    return save_student_run(student.encoder, student.head, out, preprocess=env.preprocess,
                            origin=env.origin, screen=env.screen,
                            task_size=(TASK_WIDTH, TASK_HEIGHT), task=task,
                            extra={"decisions": decisions})


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="click-test")
    p.add_argument("--train", type=int, default=600, help="teacher-labelled episodes")
    p.add_argument("--eval", type=int, default=100, help="evaluation episodes (fresh seeds)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--size", type=parse_size, default=(SIZE, SIZE),
                   help="observation HxW (the task area resized, area filter)")
    p.add_argument("--decisions", type=int, default=1,
                   help="clicks per episode at most (2 for click-collapsible)")
    p.add_argument("--modes", type=int, default=1,
                   help="the head's pointing modes, gated by the whole map (2 where the "
                        "page's state decides between visible targets)")
    p.add_argument("--preset", default="miniconv-4", help="the encoder (a MiniConv preset)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", help="keep the teacher-labelled episodes in this .npz (and reuse "
                                  "them when it exists)")
    p.add_argument("--save", metavar="RUN", help="also write the student as a training run "
                                                  "(`pinfactory export` / `serve` take it)")
    p.add_argument("--skip-eval", action="store_true", help="fit (and --save) only")
    args = p.parse_args(argv)
    if not 1 <= args.decisions <= 20:
        p.error(f"--decisions = {args.decisions}: out of range 1..20")
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    env = BrowserEnv(args.task, obs_size=args.size, filter="area", action="absolute",
                     max_steps=args.decisions)
    try:
        teacher = ScriptedPolicy(env)
        t0 = time.perf_counter()
        if args.data and Path(args.data).exists():
            saved = np.load(args.data)
            obs, targets, teacher_train = saved["obs"], saved["targets"], float(saved["success"])
            if obs.shape[1:3] != args.size:
                raise ValueError(f"--data {args.data}: observations are {obs.shape[1:3]}, "
                                 f"--size is {args.size}")
        else:
            obs, targets, teacher_train = collect(env, teacher, range(args.train),
                                                  args.decisions)
            if args.data:
                np.savez_compressed(args.data, obs=obs, targets=targets, success=teacher_train)
        t_collect = time.perf_counter() - t0
        student = Student(args.size, modes=args.modes, preset=args.preset)
        x, y = torch.from_numpy(obs), torch.from_numpy(targets)
        t0 = time.perf_counter()
        fit(student, x, y, args.epochs, args.lr, "fit")
        student.sync()
        t_fit = time.perf_counter() - t0
        if args.save:
            save(env, student, args.save, args.task, args.decisions)
        if args.skip_eval:
            return
        eval_seeds = range(10_000, 10_000 + args.eval)
        student_success = evaluate(env, student, eval_seeds, args.decisions)
        _, _, teacher_success = collect(env, teacher, eval_seeds, args.decisions)
    finally:
        env.close()
    rows = [[args.task, f"{teacher_success:.0%}", f"{student_success:.0%}", args.train,
             len(x), round(t_collect, 1), round(t_fit, 1)]]
    md = table(["task", "teacher success (HID)", "MiniConv student success (HID)",
                "train episodes", "labelled clicks", "collect s", "fit s"], rows)
    print(md)
    (RESULTS / f"webhost_distill_{args.task}.md").write_text(md + "\n")
    path = write_result(f"webhost_distill_{args.task}", {
        "config": {**vars(args), "size": list(args.size)}, "teacher_success": teacher_success,
        "student_success": student_success, "teacher_train_success": teacher_train,
        "labelled_clicks": len(x), "collect_s": t_collect, "fit_s": t_fit})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
