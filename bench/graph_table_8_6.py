"""Thesis Table 8.6: a CartPole policy graph split across device and desktop, vs flat policies.

Units (SB3 PPO, state observations): Angle Stabiliser on the device, shaping
-|theta| - 0.1|x|; Recentering on the desktop, shaping -|x| - 0.05|theta| - 0.1|delta a|; a
rule-based manager (device) delegating to the stabiliser when |theta| > 5 degrees (each unit
returns through a termination beta(s) when the angle crosses 5 degrees, k_max = 25). Each shaping
term is added to CartPole's +1 survival reward (a purely negative per-step reward teaches a
unit to end episodes early). Baselines: one flat PPO policy on the device, and the same policy
on the desktop. The environment is real-time at CartPole's 20 ms step: while a decision is
outstanding the previous action is held. Desktop units have a 100 ms deadline with the
stabiliser as local fallback. Writes bench/results/graph_table_8_6.{json,md,png}.

    .venv/bin/python bench/graph_table_8_6.py [--steps 40000] [--episodes 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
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

WORK = RESULTS / "graph_table_8_6"
PERIOD_MS = 20.0  # CartPole's tau


class ShapedReward(gym.Wrapper):
    """CartPole's +1 plus -(a|theta| + b|x| + c|delta action|)."""

    def __init__(self, env: gym.Env, theta: float, x: float, delta_a: float) -> None:
        super().__init__(env)
        self.w = (theta, x, delta_a)
        self._last: int | None = None

    def reset(self, **kwargs):
        self._last = None
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        da = 0.0 if self._last is None else abs(int(action) - self._last)
        self._last = int(action)
        shaped = r - (self.w[0] * abs(obs[2]) + self.w[1] * abs(obs[0]) + self.w[2] * da)
        return obs, float(shaped), term, trunc, info


def cartpole():
    return gym.make("CartPole-v1")


def stabiliser_env():
    return ShapedReward(cartpole(), theta=1.0, x=0.1, delta_a=0.0)


def recenter_env():
    return ShapedReward(cartpole(), theta=0.05, x=1.0, delta_a=0.1)


def configs(seed: int) -> dict[str, Path]:
    env = {"id": "CartPole-v1", "control_period_ms": PERIOD_MS}
    unit = {"kind": "sb3", "algo": "PPO"}
    hierarchy = {
        "manager": {"kind": "rule", "entry": "trainer.library.graph.rules:cartpole_manager",
                    "params": {"angle_deg": 5.0}, "edges": ["stabiliser", "recenter"]},
        "stabiliser": {"path": "stabiliser.zip", "k_min": 1, "k_max": 25, **unit,
                       "termination": "trainer.library.graph.rules:pole_upright"},
        "recenter": {"path": "recenter.zip", "k_min": 1, "k_max": 25, **unit, **REMOTE,
                     "termination": "trainer.library.graph.rules:pole_tilted",
                     "deadline_ms": 100.0, "fallback": "stabiliser"},
    }
    return deployment_configs(WORK, unit, hierarchy, seed, env)


THESIS = {"Flat (desktop)": ("448 ± 28", "38 / 62"), "Flat (device)": ("472 ± 21", "6 / 11"),
          "Hierarchical (distributed)": ("465 ± 24", "22 / 45")}


REGIMES = {"real-time 20 ms": PERIOD_MS, "turn-based": None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40_000, help="PPO steps per unit")
    p.add_argument("--episodes", type=int, default=10, help="episodes, real-time regime")
    p.add_argument("--turn-episodes", type=int, default=5, help="episodes, turn-based regime")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    WORK.mkdir(parents=True, exist_ok=True)
    train_s = {name: train_ppo(fn, args.steps, WORK / f"{name}.zip", args.seed)
               for name, fn in (("flat", cartpole), ("stabiliser", stabiliser_env),
                                ("recenter", recenter_env))}
    out = RESULTS / "graph_table_8_6.json"
    old = json.loads(out.read_text()) if out.exists() else {}
    rows = old.get("rows", {}) if old.get("steps") == args.steps else {}
    for r_i, (regime, period) in enumerate(REGIMES.items()):
        episodes = args.episodes if period else args.turn_episodes
        for i, (name, path) in enumerate(configs(args.seed).items()):
            key = f"{name}, {regime}"
            if key in rows:
                continue
            trace = WORK / f"trace_{r_i}_{i}.jsonl" if "Hier" in name else None
            rows[key] = evaluate(path, cartpole, episodes, 1000 + args.seed, period,
                                 trace_path=trace, success=lambda ret, info: ret >= 475)
            rows[key]["episodes"] = episodes
            r = rows[key]
            print(f"{key}: {r['return_mean']:.0f} ± {r['return_std']:.0f}, p50/p95 "
                  f"{r['latency_p50_ms']:.1f}/{r['latency_p95_ms']:.1f} ms, fallbacks "
                  f"{r['fallbacks']}, desktop decisions {r['desktop_decisions_pct']:.0f}%",
                  flush=True)
    lines = [f"CartPole-v1, Wi-Fi-normal emulated on every device-desktop edge (N(30, 10^2) ms "
             f"each way, 2% loss, TCP), PPO {args.steps} steps per unit, seed {args.seed}; "
             "± is std over episodes. Real-time: the environment advances every 20 ms holding "
             "the last action while a decision is outstanding. Turn-based: it waits.", "",
             "| deployment | regime | episodes | episode return | E2E latency p50 / p95 | "
             "success (≥475) | desktop decisions | held steps | fallbacks | thesis return | "
             "thesis p50 / p95 |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in rows.items():
        name, regime = key.split(", ")
        lines.append(f"| {name} | {regime} | {r['episodes']} | {r['return_mean']:.0f} ± "
                     f"{r['return_std']:.0f} | {r['latency_p50_ms']:.1f} ms / "
                     f"{r['latency_p95_ms']:.1f} ms | {100 * r['success_rate']:.0f}% | "
                     f"{r['desktop_decisions_pct']:.0f}% | {r['held_steps']} | "
                     f"{r['fallbacks']} | {THESIS[name][0]} | {THESIS[name][1]} ms |")
    md = "\n".join(lines) + "\n"
    doc = {"steps": args.steps, "seed": args.seed, "train_s": train_s, "rows": rows,
           "thesis": THESIS, "manager_threshold_deg": 5.0}
    write_outputs("graph_table_8_6", doc, md, rows, "return_mean", "episode return")
    from trainer.library.graph.call_trace import plot_timeline, read_trace

    trace = WORK / "trace_0_2.jsonl"
    if trace.exists():
        events = [e for e in read_trace(trace) if e["episode"] < 2]
        plot_timeline(events, RESULTS / "graph_table_8_6_timeline.png",
                      title="CartPole hierarchical graph, real-time: active unit per step")
    print(md)


if __name__ == "__main__":
    main()
