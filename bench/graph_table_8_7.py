"""Thesis Table 8.7: a MiniGrid DoorKey policy graph split across device and desktop.

Units (SB3 PPO on the 7x7x3 partial symbolic view): the key unit on the device (rewarded for
picking up the key, and returning as soon as it carries it: a termination beta(s)), the goal
unit on the desktop (trained from episodes that start with the key in hand: unlock the door,
reach the goal), and a rule-based manager switching on has_key. Baselines: a flat PPO policy
on the device and on the desktop. The environment is real-time at 100 ms per step (the previous
action is held while a decision is outstanding, so late decisions overshoot); edges to the
desktop cross the emulated Wi-Fi-normal link; the goal unit has a 300 ms deadline with the key
unit as local fallback. Units act by sampling from their policies. DoorKey-5x5 keeps CPU
training to a few minutes (the thesis uses 8x8). Trained units are cached in
bench/results/graph_table_8_7/ (delete a .zip to retrain it).
Writes bench/results/graph_table_8_7.{json,md,png}.

    .venv/bin/python bench/graph_table_8_7.py [--key-steps 20000] [--goal-steps 60000]
        [--flat-steps 60000] [--episodes 30] [--env MiniGrid-DoorKey-5x5-v0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from graph_deploy_common import (  # noqa: E402
    REMOTE,
    RESULTS,
    deployment_configs,
    evaluate,
    train_ppo,
    write_outputs,
)

WORK = RESULTS / "graph_table_8_7"
PERIOD_MS = 100.0
ENV_ID = "MiniGrid-DoorKey-5x5-v0"
PPO_KW = {"n_steps": 256, "batch_size": 64, "ent_coef": 0.01, "gae_lambda": 0.95}


def _base(env_id: str) -> gym.Env:
    import minigrid  # noqa: F401  (registers the environments)

    return gym.make(env_id)


def _image(env: gym.Env) -> gym.Env:
    from minigrid.wrappers import ImgObsWrapper

    return ImgObsWrapper(env)


class KeyReward(gym.Wrapper):
    """Reward 1 - 0.9 t/T for picking up the key, which ends the episode."""

    def step(self, action):
        obs, _, term, trunc, info = self.env.step(action)
        u = self.env.unwrapped
        if u.carrying is not None and u.carrying.type == "key":
            return obs, 1.0 - 0.9 * u.step_count / u.max_steps, True, trunc, info
        return obs, 0.0, term, trunc, info


class KeyInHand(gym.Wrapper):
    """Episodes start with the key already carried (the goal unit's sub-task)."""

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        u = self.env.unwrapped
        for i, cell in enumerate(u.grid.grid):
            if cell is not None and cell.type == "key":
                u.grid.grid[i] = None
                cell.cur_pos = (-1, -1)
                u.carrying = cell
        return u.gen_obs(), {}


def make(env_id: str, kind: str):
    def build():
        env = _base(env_id)
        if kind == "key":
            env = KeyReward(env)
        elif kind == "goal":
            env = KeyInHand(env)
        return _image(env)
    return build


THESIS = {"Flat (desktop)": "77 ± 9", "Flat (device)": "82 ± 7",
          "Hierarchical (distributed)": "79 ± 8"}


def configs(seed: int) -> dict[str, Path]:
    env = {"id": ENV_ID, "image_only": True, "control_period_ms": PERIOD_MS}
    # sampled actions: greedy MiniGrid policies at these budgets loop in place
    unit = {"kind": "sb3", "algo": "PPO", "deterministic": False}
    hierarchy = {
        "manager": {"kind": "rule", "entry": "trainer.library.graph.rules:doorkey_manager",
                    "params": {}, "edges": ["key", "goal"]},
        "key": {"path": "key.zip", "k_min": 1, "k_max": 16,
                "termination": "trainer.library.graph.rules:has_key_beta", **unit},
        "goal": {"path": "goal.zip", "k_min": 1, "k_max": 16, **unit, **REMOTE,
                 "deadline_ms": 300.0, "fallback": "key"},
    }
    return deployment_configs(WORK, unit, hierarchy, seed, env)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--key-steps", type=int, default=20_000)
    p.add_argument("--goal-steps", type=int, default=60_000)
    p.add_argument("--flat-steps", type=int, default=60_000)
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--env", default=ENV_ID)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    WORK.mkdir(parents=True, exist_ok=True)
    budgets = {"key": args.key_steps, "goal": args.goal_steps, "flat": args.flat_steps}
    train_s = {name: train_ppo(make(args.env, name), steps, WORK / f"{name}.zip", args.seed,
                               **PPO_KW) for name, steps in budgets.items()}
    rows = {}
    for i, (name, path) in enumerate(configs(args.seed).items()):
        trace = WORK / f"trace_{i}.jsonl" if "Hier" in name else None
        rows[name] = evaluate(path, make(args.env, "task"), args.episodes, 2000 + args.seed,
                              PERIOD_MS, trace_path=trace, success=lambda ret, info: ret > 0)
        r = rows[name]
        print(f"{name}: success {100 * r['success_rate']:.0f}%, return {r['return_mean']:.2f}, "
              f"p50/p95 {r['latency_p50_ms']:.1f}/{r['latency_p95_ms']:.1f} ms, "
              f"fallbacks {r['fallbacks']}", flush=True)
    lines = [f"{args.env}, real-time at {PERIOD_MS:.0f} ms/step, Wi-Fi-normal emulated on every "
             f"device-desktop edge, PPO steps: key {args.key_steps}, goal {args.goal_steps}, "
             f"flat {args.flat_steps}; seed {args.seed}, {args.episodes} episodes.", "",
             "| deployment | success rate | return | E2E latency p50 / p95 | desktop decisions | "
             "held steps | fallbacks | thesis success |", "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {100 * r['success_rate']:.0f}% | {r['return_mean']:.2f} ± "
                     f"{r['return_std']:.2f} | {r['latency_p50_ms']:.1f} ms / "
                     f"{r['latency_p95_ms']:.1f} ms | {r['desktop_decisions_pct']:.0f}% | "
                     f"{r['held_steps']} | {r['fallbacks']} | {THESIS[name]}% |")
    md = "\n".join(lines) + "\n"
    doc = {"env": args.env, "budgets": budgets, "episodes": args.episodes, "seed": args.seed,
           "train_s": train_s, "rows": rows, "thesis": THESIS}
    write_outputs("graph_table_8_7", doc, md, {k: {**v, "success_pct": 100 * v["success_rate"]}
                                              for k, v in rows.items()},
                  "success_pct", "success rate (%)")
    print(md)


if __name__ == "__main__":
    main()
