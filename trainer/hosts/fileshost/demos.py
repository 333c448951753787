"""The teacher's demonstrations on a files host: what a pixel student is distilled from.

:func:`record_demos` plays ``episodes`` teacher episodes (seeds 0..N-1) in FilesEnv and
writes, to ``out``:

- ``demos.npz`` (numpy arrays only, no pickled objects): ``observations`` (N, H, W, 3) uint8
  (what FilesEnv observed before each action), ``actions`` (N, A) float32 (the teacher's
  action in FilesEnv's own space), ``episode`` (N,) int32 and ``step`` (N,) int32;
- ``demos.json``: the task, the observation size and action space, and per episode its seed,
  instruction, steps and whether the tree ended as expected.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from trainer.hosts.fileshost.files_env import FilesEnv
from trainer.hosts.fileshost.files_host import FilesHost
from trainer.hosts.fileshost.files_teacher import FilesTeacher


def record_demos(host: FilesHost, out: Path, episodes: int, max_steps: int,
                 log: Callable[[str], None] = lambda text: None) -> dict[str, Any]:
    """Play and record ``episodes`` teacher episodes on ``host``; the summary written."""
    if not 1 <= episodes <= 100_000:
        raise ValueError(f"episodes = {episodes}: out of range 1..100000")
    env = FilesEnv(host=host, max_steps=max_steps)
    teacher = FilesTeacher(env)
    obs_list, act_list, ep_list, step_list, meta = [], [], [], [], []
    try:
        for i in range(episodes):
            obs, info = env.reset(seed=i)
            teacher.reset()
            won, n = False, 0
            while True:
                action = teacher.act()
                obs_list.append(obs)
                act_list.append(action)
                ep_list.append(i)
                step_list.append(n)
                obs, reward, terminated, truncated, info = env.step(action)
                n += 1
                won = won or reward > 0
                if terminated or truncated:
                    break
            meta.append({"seed": i, "instruction": info["instruction"], "steps": n,
                         "won": won})
            log(f"episode {i + 1}/{episodes}: {'won' if won else 'lost'} in {n} steps "
                f"({info['instruction']})")
    finally:
        env.close()
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "demos.npz", observations=np.stack(obs_list),
                        actions=np.stack(act_list).astype(np.float32),
                        episode=np.array(ep_list, np.int32), step=np.array(step_list, np.int32))
    summary = {"task": host.task, "episodes": episodes, "samples": len(act_list),
               "observation": list(env.observation_space.shape),
               "action": list(env.action_space.shape), "keyboard": env.text,
               "success_rate": sum(m["won"] for m in meta) / episodes}
    (out / "demos.json").write_text(json.dumps({**summary, "per_episode": meta}, indent=1)
                                    + "\n")
    return summary
