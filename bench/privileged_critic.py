"""PPO on pixel CartPole with a privileged critic (the value network sees the state) beside
plain PPO (the value network sees the pixels), at equal steps, same settings and seeds.

    .venv/bin/python -m bench.privileged_critic --steps 30000 --seeds 0 1

Both train `pinfactory train`'s PPO (miniconv-4, 4 envs, the area filter on CartPole's crop
window); the curve is the mean return of the training episodes finished in each window of
steps; after training, each actor plays `--episodes` deterministic episodes on unseen seeds.
Writes bench/results/privileged_critic.json and privileged_critic.png.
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

CRITICS = ("pixels", "state")


def episode_recorder() -> Any:
    """An SB3 callback that keeps (timestep, return) of every finished training episode."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Recorder(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.episodes: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    self.episodes.append((self.num_timesteps, float(info["episode"]["r"])))
            return True

    return Recorder()


def run_one(critic: str, steps: int, seed: int, episodes: int, out: Path) -> dict[str, Any]:
    """Train one variant and evaluate its actor; its curve, final and evaluation returns."""
    import torch

    from trainer.lab.distillation.privileged_critic import actor_model, build_privileged_model
    from trainer.lab.distillation.state_distill import student_returns
    from trainer.library.training import TrainConfig, build_model

    torch.set_num_threads(1)
    cfg = TrainConfig(task="cartpole", encoder="miniconv-4", steps=steps, seed=seed,
                      out=str(out / f"{critic}-{seed}"), progress=False, tensorboard=False,
                      filter="area", crop=True)
    t0, c0 = time.perf_counter(), time.process_time()
    model = build_model(cfg) if critic == "pixels" else build_privileged_model(cfg)
    recorder = episode_recorder()
    model.learn(steps, callback=recorder)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    actor = model if critic == "pixels" else actor_model(model, cfg)
    returns = student_returns(actor, "cartpole", episodes, seed=7_000_000 + seed,
                              preprocess=cfg.preprocess())
    last = [r for _, r in recorder.episodes[-20:]]
    return {"critic": critic, "seed": seed, "steps": steps, "train_seconds": round(wall, 1),
            "train_cpu_seconds": round(cpu, 1), "episodes": recorder.episodes,
            "final_train_return": float(np.mean(last)) if last else None,
            "eval_mean": float(np.mean(returns)), "eval_returns": returns}


def curve(episodes: list[tuple[int, float]], steps: int, window: int) -> tuple[list, list]:
    """Mean return of the episodes finished in each `window` of steps."""
    xs, ys = [], []
    for start in range(0, steps, window):
        inside = [r for t, r in episodes if start < t <= start + window]
        if inside:
            xs.append(start + window)
            ys.append(float(np.mean(inside)))
    return xs, ys


def plot(runs: list[dict[str, Any]], steps: int, window: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    colours = {"pixels": "tab:blue", "state": "tab:red"}
    labels = {"pixels": "PPO (critic on pixels)", "state": "PPO, privileged critic (state)"}
    for critic in CRITICS:
        for i, r in enumerate(x for x in runs if x["critic"] == critic):
            xs, ys = curve(r["episodes"], steps, window)
            ax.plot(xs, ys, color=colours[critic], alpha=0.85,
                    label=labels[critic] if i == 0 else None)
    ax.axhline(22, color="grey", lw=0.8, ls=":", label="random play (~22; max 500)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"training episode return (mean per {window} steps)")
    ax.set_title("Pixel CartPole, miniconv-4 actor: privileged critic vs plain PPO")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30_000, help="environment steps per run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per actor")
    p.add_argument("--window", type=int, default=2_000, help="steps per curve point")
    p.add_argument("--plot-only", action="store_true",
                   help="redraw the PNG from bench/results/privileged_critic.json")
    args = p.parse_args()
    if args.plot_only:
        data = json.loads((RESULTS / "privileged_critic.json").read_text())
        plot(data["runs"], data["steps"], args.window, RESULTS / "privileged_critic.png")
        return

    out = Path(tempfile.mkdtemp(prefix="bench-critic-"))
    runs = []
    for seed in args.seeds:
        for critic in CRITICS:
            r = run_one(critic, args.steps, seed, args.episodes, out)
            runs.append(r)
            print(f"critic {critic:<6} seed {seed}: final training return "
                  f"{r['final_train_return'] or float('nan'):.1f}, deterministic "
                  f"{r['eval_mean']:.1f} over {args.episodes} unseen seeds, "
                  f"{r['train_seconds']:.0f} s wall, {r['train_cpu_seconds']:.0f} s CPU",
                  flush=True)
    print(f"\n{'critic':<8}{'runs':>5}{'final train (median)':>22}{'eval (median)':>15}"
          f"{'wall s':>8}")
    summary = {}
    for critic in CRITICS:
        mine = [r for r in runs if r["critic"] == critic]
        finals = [r["final_train_return"] for r in mine if r["final_train_return"] is not None]
        summary[critic] = {
            "final_train_median": statistics.median(finals) if finals else None,
            "eval_median": statistics.median(r["eval_mean"] for r in mine),
            "train_seconds_median": statistics.median(r["train_seconds"] for r in mine)}
        s = summary[critic]
        print(f"{critic:<8}{len(mine):>5}{s['final_train_median'] or float('nan'):>22.1f}"
              f"{s['eval_median']:>15.1f}{s['train_seconds_median']:>8.0f}")
    plot(runs, args.steps, args.window, RESULTS / "privileged_critic.png")
    path = write_result("privileged_critic", {"steps": args.steps,
                                              "seeds": args.seeds, "summary": summary,
                                              "runs": runs})
    print(f"wrote {path} and {RESULTS / 'privileged_critic.png'}")


if __name__ == "__main__":
    main()
