"""`pinfactory eval RUN`: a trained run's return over unseen episodes.

The policy plays ``--episodes`` episodes of the run's pixel task (its filter and crop), episode
``i`` on environment seed ``--seed + i``; the seeds start at `trainer.library.training.EVAL_SEED`
(1000000, distillation's too), far from the training seeds, so none was played in training.
Actions are the policy's most likely (deterministic). It runs in torch on this machine, from
the run's model.json + model.safetensors (an SB3 model.zip only with ``--trust-pickle``).
``--gif`` writes the first episode as the device would see it: the preprocessed 84x84 frames
the policy got (the newest of each stack), upscaled.

``--split`` plays the same seeded episodes through the split loop instead, as a device does:
the run's encoder compiled to GLSL (llvmpipe profile) on this machine's GL driver, the
features over the bridge to a `pinfactory serve` of the run (split mode, a device key), the
action back as USB HID key reports to an emulated host, whose episode ``i`` starts on seed
``--seed + i``. Tasks with an emulated host only (`trainer.hosts.emulation.host_kinds`:
CartPole, MiniGrid).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from trainer.commands.options import add_trust_pickle, positive_int, refuse_overwrite

GIF_SCALE = 4  # 84x84 -> 336x336
GIF_FPS = 25


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN",
                   help="a `pinfactory train` run directory (its best model: RUN/best; a "
                        "checkpoint: RUN/checkpoints/step_N)")
    p.add_argument("--episodes", type=positive_int, default=10, help="episodes to play")
    p.add_argument("--seed", type=int, default=None,
                   help="first episode's environment seed (default: 1000000, "
                        "trainer.library.training.EVAL_SEED: seeds training never plays)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout (the line goes to stderr)")
    p.add_argument("--gif", metavar="PATH",
                   help=f"write the first episode as the policy saw it: its 84x84 frames, "
                        f"{GIF_SCALE}x upscaled, {GIF_FPS} fps")
    p.add_argument("--force", action="store_true", help="write over an existing --gif file")
    p.add_argument("--split", action="store_true",
                   help="play through the split loop (GL encoder, bridge, served head, HID "
                        "to an emulated host) instead of torch; CartPole and MiniGrid")
    add_trust_pickle(p, "evaluate a run that has only SB3's model.zip")


def run_config(run: Path) -> Any:
    """The `TrainConfig` that trained ``run`` (a run, its best/ or one of its checkpoints)."""
    from trainer.library.training import CHECKPOINTS, TrainConfig, read_record

    if not run.exists():
        raise FileNotFoundError(f"{run}: no such run directory")
    if not run.is_dir():
        raise ValueError(f"{run}: not a directory; give a `pinfactory train` run directory")
    record = read_record(run)
    if record is None and run.parent.name == CHECKPOINTS:
        record = read_record(run.parent.parent)
    if record is None:
        raise FileNotFoundError(f"{run}: no train.json; not a `pinfactory train` run")
    names = TrainConfig.__dataclass_fields__
    cfg = TrainConfig(**{k: v for k, v in record.items() if k in names})
    cfg.validate()
    return cfg


def run(args: argparse.Namespace) -> int:
    from trainer.library.run_files import load_policy
    from trainer.library.training import eval_seed, evaluate, return_scale

    path = Path(args.run)
    cfg = run_config(path)
    if args.gif:
        refuse_overwrite(args.gif, args.force)
    seed = eval_seed() if args.seed is None else args.seed
    frames: list[Any] | None = [] if args.gif else None
    if args.split:
        if args.gif:
            raise ValueError("--gif: the split loop's frames are the device's; give --gif "
                             "without --split (the same episodes in torch)")
        result, how = split_returns(path, cfg, args.episodes, seed, args.trust_pickle)
    else:
        policy = load_policy(path, trust_pickle=args.trust_pickle, algo=cfg.algo)
        result = evaluate(policy, cfg.task, args.episodes, seed,
                          preprocess=run_preprocess(path, cfg), frames=frames)
        how = "torch"
    assert result is not None  # no stop was given
    line = (f"eval {path}: return {result.line()} (deterministic actions, {how}; "
            f"{return_scale(cfg.task)})")
    if frames is not None:
        write_gif(frames, Path(args.gif))
        line += f"; episode 1 in {args.gif}"
    if args.json:
        print(line, file=sys.stderr)
        print(json.dumps({"run": str(path), "task": cfg.task, **result.to_dict(),
                          "returns": result.returns, "actions": "deterministic",
                          "loop": "split" if args.split else "torch", "gif": args.gif}))
    else:
        print(line)
    return 0




def run_preprocess(run: Path, cfg: Any) -> Any:
    """The preprocess the run's encoder was trained on: its encoder.json's (what export gives
    the device), else the train config's (a NatureCNN run, a checkpoint folder)."""
    from shaders.encoder_file import EncoderFile
    from shaders.preprocess import Preprocess

    if (run / "encoder.json").is_file():
        recorded = EncoderFile.load(run).metadata.get("preprocess")
        if recorded is not None:
            return Preprocess.from_dict(recorded)
    return cfg.preprocess()
SPLIT_DEADLINE_S = 2.0  # far above a loopback answer: the figure is the policy's, not the load's


def split_returns(run: Path, cfg: Any, episodes: int, seed: int,
                  trust_pickle: bool) -> tuple[Any, str]:
    """``episodes`` seeded episodes through the split loop (see the module); the result and a
    few words on how it was played."""
    import tempfile

    from trainer.hosts.emulation.host_kinds import host_kind
    from trainer.hosts.emulation.loop import policy_server, run_emulated_device, write_keys
    from trainer.library.run_files import run_bundle
    from trainer.library.training import EvalResult

    try:
        kind = host_kind(cfg.task, "--split")
    except ValueError as exc:
        raise ValueError(f"{exc}; leave --split out to evaluate it in torch") from None
    with tempfile.TemporaryDirectory(prefix="pinfactory-eval-") as tmp:
        work = Path(tmp)
        # the host's window: the run's own preprocess, or the crop that finds its picture there
        bundle = run_bundle(run, "llvmpipe", kind.preprocess()).write(work / "bundle")
        keys_file, key = write_keys(work)
        extra = ["--trust-pickle"] if trust_pickle else None
        with policy_server(run, "split", keys_file, extra=extra) as port:
            loop = run_emulated_device(port, key, "split", bundle,
                                       episodes * (kind.max_steps + 1), seed=seed,
                                       deadline_s=SPLIT_DEADLINE_S, episodes=episodes,
                                       task=cfg.task)
    if len(loop.returns) < episodes:
        raise RuntimeError(f"--split: {len(loop.returns)} of {episodes} episodes finished in "
                           f"{loop.decisions} decisions ({loop.timeouts} timeouts)")
    how = (f"split loop: GL encoder, {loop.stats['bytes_per_decision']:.0f} B a decision, "
           f"{loop.timeouts} timeouts")
    return EvalResult(loop.returns[:episodes], seed), how


def write_gif(frames: list[Any], path: Path, scale: int = GIF_SCALE, fps: int = GIF_FPS) -> None:
    """The (84, 84, 3) uint8 ``frames`` as an animated GIF, each pixel a ``scale``-square."""
    import numpy as np
    from PIL import Image

    images = [Image.fromarray(np.repeat(np.repeat(f, scale, axis=0), scale, axis=1))
              for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 // fps, loop=0)
