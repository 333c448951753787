"""Greedy vs sampled actions: the same trained policies, the same episodes, side by side.

For each run named (directories holding ``model.zip`` and ``config.json``, e.g. checkpoints
along one training run), every virtual-clock mode is played for ``--episodes`` episodes
twice: with the policy's most likely action (greedy) and with actions sampled from its
distribution (the policy PPO trained). Episode i starts from the same environment seed in
every cell, so the two columns differ only in how actions are picked.

    .venv/bin/python bench/calf_actions.py RUN [RUN ...] [--episodes 50] [--name NAME]

Writes bench/results/NAME.{md,json,png} (default calf_actions).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from calf_common import RESULTS, write  # noqa: E402

from trainer.lab.calf.calf_envs import env_spec  # noqa: E402
from trainer.lab.calf.calf_training import load_run_config  # noqa: E402
from trainer.lab.calf.evaluate import SIM_MODES, evaluate_sim, mode_edge  # noqa: E402
from trainer.lab.calf.policy import ACTION_CHOICES, PolicyRunner  # noqa: E402
from trainer.lab.calf.report import MODE_LABELS  # noqa: E402


def run_label(run: Path) -> str:
    """``regime@steps`` from a run's config, e.g. ``full@1200000``."""
    cfg = load_run_config(run)
    return f"{cfg.env}/{cfg.regime}@{cfg.steps}"


def measure(run: Path, episodes: int) -> dict[str, dict[str, float]]:
    """Success rate and mean return per (actions, mode) for one run."""
    label = run_label(run)
    cfg = load_run_config(run)
    spec = env_spec(cfg.env)
    out: dict[str, dict[str, float]] = {}
    for actions in ACTION_CHOICES:
        runner = PolicyRunner(run / "model.zip", spec, actions)
        for mode in SIM_MODES:
            t0 = time.monotonic()
            res = evaluate_sim(runner, spec, mode_edge(mode), episodes, delivery=cfg.delivery())
            summary = res.summary()
            out[f"{actions}/{mode}"] = {"success": summary["success"],
                                        "return": summary["return"]}
            print(f"  {label} {actions} {mode}: success {summary['success']:.2f} "
                  f"({time.monotonic() - t0:.0f} s)", flush=True)
    return out


def table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    head = ["run"] + [f"{MODE_LABELS[m]} {a}" for m in SIM_MODES for a in ACTION_CHOICES]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, cells in results.items():
        vals = [f"{100 * cells[f'{a}/{m}']['success']:.0f}%" for m in SIM_MODES
                for a in ACTION_CHOICES]
        rows.append(f"| {label} | " + " | ".join(vals) + " |")
    return "\n".join(rows)


def plot(results: dict[str, dict[str, dict[str, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SIM_MODES), figsize=(4 * len(SIM_MODES), 3.6), sharey=True)
    labels = list(results)
    for ax, mode in zip(axes, SIM_MODES, strict=True):
        for i, actions in enumerate(ACTION_CHOICES):
            ys = [100 * results[r][f"{actions}/{mode}"]["success"] for r in labels]
            ax.bar([x + 0.4 * i for x in range(len(labels))], ys, width=0.4, label=actions)
        ax.set_title(MODE_LABELS[mode])
        ax.set_xticks([x + 0.2 for x in range(len(labels))], labels, rotation=30, ha="right",
                      fontsize=7)
    axes[0].set_ylabel("success rate (%)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--name", default="calf_actions")
    args = p.parse_args()
    results = {run_label(r): measure(r, args.episodes) for r in args.runs}
    md = (f"Success rate, greedy vs sampled actions, {args.episodes} virtual-clock episodes "
          f"per cell (the same environment seeds in every cell).\n\n{table(results)}")
    plot(results, RESULTS / f"{args.name}.png")
    write(args.name, md, {"episodes": args.episodes, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
