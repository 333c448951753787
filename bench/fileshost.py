"""The files teacher on every FilesEnv task, in-process and through the device, over unseen seeds.

The host is `trainer.hosts.fileshost.FilesHost` (what `pinfactory fileshost run` runs): Xvfb,
PCManFM in its bubblewrap sandbox over a scratch tree made from the seed, AT-SPI, the host's
HID driver. In-process, FilesEnv plays each seed with the teacher's actions (HID reports
through the gadget nodes; the keyboard for the tasks that type or Ctrl+click). Through the
device, each decision is one `pinfactory device run --decisions 1` (x11 capture of the host's
display, server-only, the HID sink writing the absolute mouse's reports to the host's node)
answered by the teacher in a policy server of this process, for the five pointer-only tasks.
Success is read from the tree on disk (and the window for the open / select tasks). After
every episode the sentinel file beside the tree is checked unchanged.

    .venv/bin/python -m bench.fileshost [--seeds 10] [--first-seed 5000] [--device-seeds 10]
        [--tasks select-file,...] [--max-steps 30]

Results: bench/results/fileshost.json and .md.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bench.common import machine, table, write_result
from trainer.hosts.fileshost.device_play import (
    TeacherHandler,
    TeacherServer,
    play_files_device,
    write_device_config,
)
from trainer.hosts.fileshost.files_env import FilesEnv
from trainer.hosts.fileshost.files_teacher import FilesTeacher, play_files_episode
from trainer.hosts.fileshost.tasks import DEVICE_TASKS, TASKS


def bench_env(task: str, seeds: list[int], max_steps: int) -> dict:
    env = FilesEnv(task, max_steps=max_steps)
    teacher = FilesTeacher(env)
    wins, steps, walls, failed, sentinel = 0, [], [], [], True
    try:
        for seed in seeds:
            t0 = time.perf_counter()
            try:
                ret, n, _ = play_files_episode(env, teacher, seed=seed)
            except RuntimeError as exc:  # the teacher found no way on: a failed episode
                print(f"{task} seed {seed}: {exc}", flush=True)
                ret, n = 0.0, max_steps
            walls.append(time.perf_counter() - t0)
            wins += ret > 0
            steps.append(n)
            if ret <= 0:
                failed.append(seed)
            sentinel = sentinel and env.host.sentinel_intact()
    finally:
        env.close()
    return {"task": task, "episodes": len(seeds), "success": wins / len(seeds),
            "failed_seeds": failed, "steps_mean": statistics.mean(steps),
            "episode_s_median": statistics.median(walls), "sentinel_intact": sentinel,
            "keyboard": env.text}


def bench_device(task: str, seeds: list[int], decisions: int) -> dict:
    env = FilesEnv(task, max_steps=decisions)
    teacher = FilesTeacher(env)
    wins, made, runs, walls, failed, sentinel = 0, [], [], [], [], True
    try:
        with TeacherServer(TeacherHandler(teacher)) as server, \
                tempfile.TemporaryDirectory() as tmp:
            cfg = write_device_config(env, server.port, Path(tmp) / "device.toml")
            for seed in seeds:
                t0 = time.perf_counter()
                try:
                    won, n, wall = play_files_device(env, teacher, cfg, seed, decisions)
                except RuntimeError as exc:
                    print(f"{task} seed {seed} (device): {exc}", flush=True)
                    won, n, wall = False, decisions, []
                walls.append(time.perf_counter() - t0)
                runs += wall
                wins += won
                made.append(n)
                if not won:
                    failed.append(seed)
                sentinel = sentinel and env.host.sentinel_intact()
    finally:
        env.close()
    return {"task": task, "episodes": len(seeds), "success": wins / len(seeds),
            "failed_seeds": failed, "decisions_mean": statistics.mean(made),
            "device_run_s_median": statistics.median(runs),
            "episode_s_median": statistics.median(walls), "sentinel_intact": sentinel}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10, help="in-process episodes per task")
    p.add_argument("--device-seeds", type=int, default=10,
                   help="episodes per pointer task through the device (0: none)")
    p.add_argument("--first-seed", type=int, default=5000)
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--max-steps", type=int, default=30)
    p.add_argument("--name", default="fileshost",
                   help="results file name (bench/results/NAME.json and .md)")
    args = p.parse_args(argv)
    for field in ("seeds", "device_seeds"):
        if not 0 <= getattr(args, field) <= 10_000:
            raise SystemExit(f"--{field.replace('_', '-')} {getattr(args, field)}: out of "
                             "range 0..10000")
    tasks = [t for t in args.tasks.split(",") if t]
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    dseeds = list(range(args.first_seed, args.first_seed + args.device_seeds))
    t0 = time.perf_counter()
    env_rows = []
    for task in tasks if seeds else []:
        env_rows.append(bench_env(task, seeds, args.max_steps))
        print(env_rows[-1], flush=True)
    dev_rows = []
    for task in [t for t in tasks if t in DEVICE_TASKS] if args.device_seeds else []:
        dev_rows.append(bench_device(task, dseeds, 20))
        print(dev_rows[-1], flush=True)
    total = time.perf_counter() - t0
    data = {"machine": machine(), "seeds": [seeds[0], seeds[-1]] if seeds else [],
            "device_seeds": [dseeds[0], dseeds[-1]] if dseeds else [], "env": env_rows,
            "device": dev_rows, "wall_s": round(total, 1)}
    md = []
    if env_rows:
        md += ["In-process (FilesEnv, HID through the gadget nodes):", "",
               table(["task", "keyboard", "episodes", "success", "steps (mean)",
                      "episode s (median)", "failed seeds", "sentinel unchanged"],
                     [[r["task"], "yes" if r["keyboard"] else "no", r["episodes"],
                       f"{r['success']:.0%}", f"{r['steps_mean']:.1f}",
                       f"{r['episode_s_median']:.2f}", r["failed_seeds"] or "-",
                       "yes" if r["sentinel_intact"] else "NO"] for r in env_rows]), ""]
    if dev_rows:
        md += ["Through the device (`device run --decisions 1` per decision, x11 capture, "
               "absolute-mouse HID sink):", "",
               table(["task", "episodes", "success", "decisions (mean)",
                      "device run s (median)", "episode s (median)", "failed seeds",
                      "sentinel unchanged"],
                     [[r["task"], r["episodes"], f"{r['success']:.0%}",
                       f"{r['decisions_mean']:.1f}", f"{r['device_run_s_median']:.2f}",
                       f"{r['episode_s_median']:.2f}", r["failed_seeds"] or "-",
                       "yes" if r["sentinel_intact"] else "NO"] for r in dev_rows]), ""]
    md.append(f"Whole bench: {total:.0f} s.")
    path = write_result(args.name, data)
    path.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
