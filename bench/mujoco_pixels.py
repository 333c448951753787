"""The thesis's pixel tasks (Tables 7.2-7.4): Walker2d (PPO), Hopper (SAC), Pendulum (DDPG)
from 84x84x9 pixels, miniconv-4, miniconv-16 and NatureCNN from scratch at equal steps, and the
miniconv-4 student distilled from a state teacher (``pinfactory train --teacher state``).

    .venv/bin/python -m bench.mujoco_pixels --render            # render cost per step
    .venv/bin/python -m bench.mujoco_pixels --task hopper --steps 2000 --wall 150
    .venv/bin/python -m bench.mujoco_pixels --task hopper --distill --steps 2000 \\
        --teacher-steps 10000

Each run trains `pinfactory train`'s model (`trainer.library.training.build_model`) and records
every finished training episode; best / final / mean are the largest episode return, the mean of the
last 10 episodes and the mean of all (the thesis's tables: best, final, mean over its
episodes). `--wall` stops a run early (the steps it reached are recorded). A distilled run's
curve is its DAgger rounds (labelled pixel steps, deterministic student return).
Results merge into bench/results/mujoco_pixels_<task>.json (a run replaces the earlier run of
its encoder and kind) beside mujoco_pixels_<task>.png; render costs go to
bench/results/mujoco_pixels_render.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, write_result

TASK_ALGOS = {"walker2d": "ppo", "hopper": "sac", "pendulum": "ddpg"}
ENCODERS = ("miniconv-4", "miniconv-16", "nature-cnn")
# the thesis's (best, final, mean) returns and episodes, Tables 7.2-7.4
THESIS = {
    "walker2d": {"miniconv-4": (3640, 3360, 2680), "miniconv-16": (3800, 3184, 2320),
                 "nature-cnn": (3600, 3296, 2800), "episodes": 2000},
    "hopper": {"miniconv-4": (2680, 2360, 1680), "miniconv-16": (2640, 2200, 1600),
               "nature-cnn": (2656, 2240, 1720), "episodes": 2000},
    "pendulum": {"miniconv-4": (-140, -192, -244), "miniconv-16": (-136, -180, -232),
                 "nature-cnn": (-142, -248, -288), "episodes": 1000},
}
FINAL_EPISODES = 10


RENDER_VARIANTS = ("default", "effects_off", "cheap", "cheap_x4")


def render_variant(task: str, variant: str, steps: int) -> float:
    """Median step+render ms of one scene variant at 84x84: MuJoCo's ``default`` scene; it
    with shadows, reflections, skybox, fog and haze off (``effects_off``); ``cheap``,
    `trainer.library.pixel_envs.MujocoPixels` (that, plus no multisampling and an 84x84 offscreen
    buffer); ``cheap_x4``, four of those stepped in turn in one process, as PPO's 4 envs are."""
    from trainer.library.pixel_envs import PIXEL_TASKS, make_mujoco_env  # noqa: I001  (first: MUJOCO_GL)
    import gymnasium as gym
    import mujoco

    if variant.startswith("cheap"):
        envs = [make_mujoco_env(task) for _ in range(4 if variant == "cheap_x4" else 1)]
    else:
        envs = [gym.make(PIXEL_TASKS[task], render_mode="rgb_array", width=84, height=84)]
    if variant == "effects_off":
        flags = envs[0].unwrapped.mujoco_renderer._get_viewer("rgb_array").scn.flags
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG",
                     "mjRND_HAZE"):
            flags[getattr(mujoco.mjtRndFlag, flag)] = 0
    try:
        for i, env in enumerate(envs):
            env.reset(seed=i)
            env.action_space.seed(i)
        times = []
        for _ in range(steps):
            for env in envs:
                t0 = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if not variant.startswith("cheap"):  # MujocoPixels renders in step
                    env.render()
                times.append(time.perf_counter() - t0)
                if terminated or truncated:
                    env.reset()
        return 1000 * statistics.median(times[5 * len(envs):])
    finally:
        for env in envs:
            env.close()


def render_costs(steps: int, repeats: int = 3) -> list[dict[str, Any]]:
    """`render_variant` of each variant and MuJoCo task, each measured in a fresh process
    (the first GL context of a process renders slower than later ones here), ``repeats``
    times interleaved; the medians."""
    import subprocess
    import sys

    rows = []
    for task in ("hopper", "walker2d"):
        times: dict[str, list[float]] = {v: [] for v in RENDER_VARIANTS}
        for _ in range(repeats):
            for variant in RENDER_VARIANTS:
                proc = subprocess.run([sys.executable, "-m", "bench.mujoco_pixels",
                                       "--render-one", task, variant, str(steps)],
                                      capture_output=True, text=True, check=True)
                times[variant].append(float(proc.stdout.split()[-1]))
        rows.append({"task": task, "steps": steps, "repeats": repeats,
                     **{f"{v}_ms": statistics.median(t) for v, t in times.items()},
                     "all_ms": times})
    return rows


def episode_recorder(wall: float) -> Any:
    """An SB3 callback keeping (timestep, return) of every finished training episode; it
    stops training after ``wall`` seconds."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Recorder(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.episodes: list[tuple[int, float]] = []
            self.start = time.perf_counter()
            self.stopped = False

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    self.episodes.append((self.num_timesteps, float(info["episode"]["r"])))
            self.stopped = time.perf_counter() - self.start > wall
            return not self.stopped

    return Recorder()


def stats(returns: list[float]) -> dict[str, Any]:
    """Best, final (mean of the last `FINAL_EPISODES`) and mean return, and the count."""
    if not returns:
        return {"best": None, "final": None, "mean": None, "episodes": 0}
    return {"best": max(returns), "final": float(np.mean(returns[-FINAL_EPISODES:])),
            "mean": float(np.mean(returns)), "episodes": len(returns)}


def train_one(task: str, encoder: str, steps: int, wall: float, seed: int,
              out: Path) -> dict[str, Any]:
    """One from-scratch run: its episodes, statistics, steps reached and wall seconds."""
    import torch

    from trainer.library.training import TrainConfig, build_model

    torch.set_num_threads(1)
    cfg = TrainConfig(algo=TASK_ALGOS[task], task=task, encoder=encoder, steps=steps,
                      seed=seed, out=str(out / f"{task}-{encoder}"), progress=False,
                      tensorboard=False)
    cfg.validate()
    model = build_model(cfg)
    recorder = episode_recorder(wall)
    t0 = time.perf_counter()
    model.learn(steps, callback=recorder)
    seconds = time.perf_counter() - t0
    model.get_env().close()
    returns = [r for _, r in recorder.episodes]
    return {"task": task, "encoder": encoder, "algo": cfg.algo, "kind": "scratch",
            "seed": seed, "steps_budget": steps, "steps": int(model.num_timesteps),
            "stopped_by_wall": recorder.stopped, "seconds": round(seconds, 1),
            "steps_per_second": round(model.num_timesteps / seconds, 1),
            "curve": recorder.episodes, **stats(returns)}


def distill_one(task: str, steps: int, teacher_steps: int, rounds: int, seed: int,
                out: Path, teacher_file: str | None = None) -> dict[str, Any]:
    """The miniconv-4 PPO student distilled from the task's state teacher (trained, or the
    one in ``teacher_file``)."""
    from trainer.lab.distillation.state_distill import DistillConfig, distill
    from trainer.library.training import TrainConfig

    cfg = TrainConfig(algo="ppo", task=task, encoder="miniconv-4", steps=steps, seed=seed,
                      out=str(out / f"{task}-distilled"), progress=False, tensorboard=False)
    dcfg = DistillConfig(teacher_steps=teacher_steps, rounds=rounds, eval_episodes=5,
                         n_envs=4, teacher_file=teacher_file)
    t0 = time.perf_counter()
    result = distill(cfg, dcfg)
    seconds = time.perf_counter() - t0
    curve = [(r.samples, r.student_return) for r in result.rounds]
    return {"task": task, "encoder": "miniconv-4", "algo": "ppo", "kind": "distilled",
            "seed": seed, "steps": steps, "teacher_steps": result.teacher_steps,
            "teacher_file": teacher_file,
            "teacher_return": result.teacher_return, "seconds": round(seconds, 1),
            "curve": curve, "student_return": result.student_return,
            "best": max(r for _, r in curve), "final": result.student_return,
            "mean": float(np.mean([r for _, r in curve])), "episodes": 5 * len(curve)}


def plot(task: str, runs: list[dict[str, Any]], path: Path) -> None:
    """One task's learning curves: a running mean of the training episodes per encoder and
    the distilled student's per-round returns; the thesis's final returns in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    colours = {"miniconv-4": "tab:blue", "miniconv-16": "tab:orange", "nature-cnn": "tab:green"}
    for r in runs:
        if not r["curve"]:
            continue
        xs, ys = (np.asarray(v, float) for v in zip(*r["curve"], strict=True))
        if r["kind"] == "distilled":
            ax.plot(xs, ys, "o-", color="tab:red", label="miniconv-4 distilled (DAgger rounds)")
            continue
        smooth = [ys[max(0, i + 1 - FINAL_EPISODES):i + 1].mean() for i in range(len(ys))]
        ax.plot(xs, smooth, ".-", color=colours[r["encoder"]], ms=3,
                label=f"{r['encoder']} from scratch ({r['algo'].upper()})")
    thesis = ", ".join(f"{e} {THESIS[task][e][1]}" for e in colours)
    ax.set_xlabel("environment steps (distilled: labelled pixel steps)")
    ax.set_ylabel(f"episode return (trailing mean of {FINAL_EPISODES})")
    ax.set_title(f"Pixel {task}. Thesis final returns after {THESIS[task]['episodes']} "
                 f"episodes: {thesis}", fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def load(name: str) -> dict[str, Any]:
    """Earlier results of ``bench/results/<name>.json`` (empty if none)."""
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else {}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--render", action="store_true", help="measure step+render cost only")
    p.add_argument("--render-steps", type=int, default=300)
    p.add_argument("--render-one", nargs=3, metavar=("TASK", "VARIANT", "STEPS"),
                   help=argparse.SUPPRESS)
    p.add_argument("--task", choices=list(TASK_ALGOS))
    p.add_argument("--encoders", nargs="+", default=list(ENCODERS), choices=ENCODERS)
    p.add_argument("--steps", type=int, default=2_000, help="environment steps per run")
    p.add_argument("--wall", type=float, default=150.0, help="seconds at most per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--distill", action="store_true", help="the distilled miniconv-4 only")
    p.add_argument("--teacher-steps", type=int, default=10_000)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--teacher-file", help="a saved teacher (teacher.zip) instead of training")
    p.add_argument("--plot-only", action="store_true",
                   help="redraw --task's PNG from its JSON")
    args = p.parse_args()
    if args.render_one:
        task, variant, steps = args.render_one
        print(render_variant(task, variant, int(steps)))
        return
    if args.render:
        rows = render_costs(args.render_steps)
        for row in rows:
            print(f"{row['task']:<9} step+render at 84x84: default scene "
                  f"{row['default_ms']:.1f} ms, effects off {row['effects_off_ms']:.1f} ms, "
                  f"cheap scene (MujocoPixels) {row['cheap_ms']:.2f} ms, 4 cheap envs in "
                  f"one process {row['cheap_x4_ms']:.2f} ms")
        write_result("mujoco_pixels_render", {"render": rows})
    if args.task and args.plot_only:
        name = f"mujoco_pixels_{args.task}"
        plot(args.task, load(name)["runs"], RESULTS / f"{name}.png")
        return
    if args.task:
        out = Path(tempfile.mkdtemp(prefix="bench-mujoco-"))
        if args.distill:
            new = [distill_one(args.task, args.steps, args.teacher_steps, args.rounds,
                               args.seed, out, args.teacher_file)]
        else:
            new = [train_one(args.task, e, args.steps, args.wall, args.seed, out)
                   for e in args.encoders]
        for r in new:
            print(f"{r['task']:<9}{r['encoder']:<12}{r['kind']:<10} steps {r['steps']:>6} "
                  f"({r['seconds']:.0f} s): best {r['best']}, final {r['final']}, "
                  f"mean {r['mean']}, episodes {r['episodes']}", flush=True)
        name = f"mujoco_pixels_{args.task}"
        keys = {(r["encoder"], r["kind"]) for r in new}
        runs = [r for r in load(name).get("runs", [])
                if (r["encoder"], r["kind"]) not in keys] + new
        write_result(name, {"task": args.task, "thesis": THESIS[args.task], "runs": runs})
        plot(args.task, runs, RESULTS / f"{name}.png")


if __name__ == "__main__":
    main()
