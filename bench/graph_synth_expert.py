"""The privileged expert and its DAgger students: which expert view a memoryless student on the
7x7x3 egocentric view imitates best, per environment.

For each environment and expert view (``explore``: plans on the cells seen this episode,
walking to unseen cells until what it needs is in view; ``omniscient``: plans on the full grid)
it measures the expert's own success and episode length, then trains a DAgger student (the
pipeline's SB3 PPO teacher network) on ``--steps`` environment steps and measures the student's
success with sampled actions on held-out episode seeds, as the pipeline's rollouts act.
Writes bench/results/graph_synth_expert[_NAME].{json,md}.

    .venv/bin/python bench/graph_synth_expert.py [--envs MiniGrid-KeyCorridorS3R3-v0,...] \\
        [--steps 40000] [--iterations 5] [--episodes 100] [--name NAME]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from graph_synth_common import write

from trainer.lab.synthesis.dagger import DaggerConfig, train_dagger
from trainer.lab.synthesis.expert import VIEWS, Expert
from trainer.lab.synthesis.grid_envs import make_env
from trainer.lab.synthesis.rollouts import collect
from trainer.lab.synthesis.teacher import load_teacher

DEFAULT = ("MiniGrid-KeyCorridorS3R3-v0,MiniGrid-UnlockPickup-v0,MiniGrid-FourRooms-v0,"
           "MiniGrid-MemoryS13-v0")
HELD_OUT = 777_000  # episode seeds of the student evaluation (DAgger uses 0.. and 10000*i..)


def expert_success(env_id: str, view: str, episodes: int) -> tuple[float, float, float]:
    """(success %, mean episode length, ms per step) of the expert on held-out seeds."""
    env = make_env(env_id)
    expert = Expert(env, view)
    wins, lengths, t0 = [], [], time.perf_counter()
    try:
        for ep in range(episodes):
            won, n = expert.play(HELD_OUT + ep)
            wins.append(won)
            lengths.append(n)
    finally:
        env.close()
    ms = 1e3 * (time.perf_counter() - t0) / max(sum(lengths), 1)
    return 100.0 * float(np.mean(wins)), float(np.mean(lengths)), ms


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default=DEFAULT)
    p.add_argument("--views", default=",".join(VIEWS))
    p.add_argument("--steps", type=int, default=40_000)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--name", default="", help="suffix of the result files")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows: dict[str, dict[str, dict]] = {}
    lines = [f"### Expert views and DAgger students ({a.steps} environment steps, "
             f"{a.iterations} iterations; {a.episodes} held-out episodes each)", "",
             "| environment | expert view | expert SR (%) | expert length | student SR (%) | "
             "student length | DAgger time (s) |", "|---|---|---|---|---|---|---|"]
    for env_id in a.envs.split(","):
        rows[env_id] = {}
        for view in a.views.split(","):
            sr, length, ms = expert_success(env_id, view, a.episodes)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                doc = train_dagger(env_id, DaggerConfig(steps=a.steps, iterations=a.iterations,
                                                        view=view), Path(tmp) / "t.zip")
                seconds = time.perf_counter() - t0
                teacher = load_teacher(Path(tmp) / "t.zip", env_id)
                data = _episodes(teacher, env_id, a.episodes)
            student = 100.0 * float(data["ep_success"].mean())
            slen = float(len(data["actions"]) / len(data["ep_success"]))
            rows[env_id][view] = {"expert_success_pct": sr, "expert_length": length,
                                  "expert_ms_per_step": ms, "student_success_pct": student,
                                  "student_length": slen, "dagger_seconds": seconds,
                                  "history": doc["history"]}
            lines.append(f"| {env_id} | {view} | {sr:.1f} | {length:.1f} | {student:.1f} | "
                         f"{slen:.1f} | {seconds:.0f} |")
            print(lines[-1], flush=True)
    write("graph_synth_expert" + (f"_{a.name}" if a.name else ""),
          {"args": vars(a), "envs": rows}, "\n".join(lines))


def _episodes(teacher, env_id: str, episodes: int) -> dict[str, np.ndarray]:
    """Exactly ``episodes`` sampled-action episodes of the student on held-out seeds."""
    parts = [collect(teacher, env_id, 1, HELD_OUT + ep) for ep in range(episodes)]
    return {"ep_success": np.concatenate([d["ep_success"] for d in parts]),
            "actions": np.concatenate([d["actions"] for d in parts])}


if __name__ == "__main__":
    main()
