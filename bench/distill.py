"""Distillation from a state teacher on pixel CartPole: learning curve per DAgger round, then
the student over many unseen seeds, on torch and through the split loop on the GL executor.

    .venv/bin/python -m bench.distill --steps 45000 --rounds 15 --episodes 100
    .venv/bin/python -m bench.distill --run RUN_DIR --episodes 100 --decisions 10000

(``--run``: evaluate a run `pinfactory train --teacher state` or `pinfactory demo --out`
saved, instead of distilling one; on its own task, which for a task other than CartPole
evaluates on torch only.)

Writes bench/results/distill.json and distill.png (student and teacher return per round), or
distill_<task>.json and .png for a run of another task.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from bench.common import RESULTS, write_result
from trainer.lab.distillation.state_distill import DistillConfig


def main() -> None:
    from shaders.compiler import compile_encoder
    from shaders.encoder_file import EncoderFile
    from trainer.hosts.emulation.loop import policy_server, run_emulated_device, write_keys
    from trainer.lab.distillation.state_distill import distill, student_returns
    from trainer.library.training import TrainConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--encoder", default="miniconv-4")
    p.add_argument("--steps", type=int, default=45_000)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--episodes", type=int, default=100, help="unseen-seed evaluation episodes")
    p.add_argument("--decisions", type=int, default=0,
                   help="decisions through the split loop on GL (0: skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run", type=Path, help="evaluate this saved run instead of distilling")
    p.add_argument("--filter", default="area", choices=("nearest", "area"))
    p.add_argument("--no-crop", dest="crop", action="store_false")
    p.add_argument("--state-loss", type=float, default=DistillConfig.state_loss,
                   help="weight of the state-regression loss on the features (0: off)")
    args = p.parse_args()
    torch.set_num_threads(1)  # as training: a second thread only contends on 2 cores

    out = Path(tempfile.mkdtemp(prefix="bench-distill-"))
    if args.run:
        from trainer.library.serve.heads import PolicyHead

        head = PolicyHead.load(args.run)
        run_dir, student, pre = args.run, head.model, head.preprocess
        saved_run = json.loads((args.run / "train.json").read_text())
        task = saved_run["task"]
        data = {"run": str(args.run), "task": task, "distill": saved_run.get("distill")}
        if args.decisions and task != "cartpole":
            p.error(f"--decisions: the split loop plays CartPole; {args.run} is a {task} run")
    else:
        task = "cartpole"
        cfg = TrainConfig(task=task, encoder=args.encoder, steps=args.steps,
                          seed=args.seed, out=str(out / "run"), progress=False,
                          tensorboard=False)
        dcfg = DistillConfig(rounds=args.rounds, filter=args.filter, crop=args.crop,
                             state_loss=args.state_loss)
        pre = dcfg.preprocess(cfg.task)
        t0 = time.perf_counter()
        result = distill(cfg, dcfg)
        train_s = time.perf_counter() - t0
        run_dir, student = result.out, result.student
        data = {"config": {**asdict(cfg), **asdict(dcfg)}, "train_seconds": round(train_s, 1),
                **result.summary()}
        print(f"distilled in {train_s:.0f} s")
    name = "distill" if task == "cartpole" else f"distill_{task}"
    if data.get("distill") or data.get("rounds"):
        rounds = (data.get("distill") or data)["rounds"]
        _plot(rounds, RESULTS / f"{name}.png", task)
    # seeds far from the training (seed + i) and the per-round evaluation (1_000_000 + seed + i)
    returns = student_returns(student, task, args.episodes, seed=5_000_000, preprocess=pre)
    data.update({"eval_episodes": args.episodes,
            "eval_mean": float(np.mean(returns)), "eval_min": float(np.min(returns)),
            "eval_median": float(np.median(returns))})
    success = ""
    if task.startswith("minigrid"):  # a MiniGrid episode scores only when it reaches the goal
        data["eval_success"] = float(np.mean(np.asarray(returns) > 0))
        success = f", success {data['eval_success']:.0%}"
    print(f"student over {args.episodes} unseen seeds (torch): mean "
          f"{data['eval_mean']:.3f}, median {data['eval_median']:.3f}, min "
          f"{data['eval_min']:.3f}{success}")
    if args.decisions:
        saved = EncoderFile.load(run_dir)
        bundle = compile_encoder(saved.spec, saved.weights, "llvmpipe",
                                 preprocess=pre).write(out / "bundle")
        keys_file, key = write_keys(out)
        with policy_server(run_dir, "split", keys_file) as port:
            loop = run_emulated_device(port, key, "split", bundle, args.decisions, seed=4242)
        data["split_loop"] = {"decisions": loop.decisions, "episodes": loop.episodes,
                              "mean_return": loop.mean_return}
        print(f"split loop on GL: {loop.episodes} episodes, mean return {loop.mean_return:.1f}")
    path = write_result(name, data)
    print(f"wrote {path}")


def _plot(rounds: list[dict], path: Path, task: str) -> None:
    """Student and teacher return per DAgger round (`RoundStats` as dicts)."""
    import matplotlib

    from trainer.library.training import MAX_RETURN

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = [r["samples"] for r in rounds]
    ax.plot(x, [r["student_return"] for r in rounds], "o-", label="pixel student (miniconv)")
    ax.plot(x, [r["teacher_return"] for r in rounds], "s--", label="state teacher")
    if task in MAX_RETURN:
        ax.axhline(MAX_RETURN[task], color="grey", lw=0.8)
    ax.set_xlabel("labelled pixel frames (DAgger rounds)")
    ax.set_ylabel("return (5 evaluation episodes)")
    ax.set_title(f"{task}: DAgger from a state teacher")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
