"""`pinfactory train`: train a pixel policy and save the model, encoder and head weights."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from trainer.commands.options import add_trust_pickle

if TYPE_CHECKING:
    from trainer.training import TrainConfig

# the `DistillConfig` fields the command line sets, each only with --teacher state
TEACHER_OPTIONS = ("teacher_steps", "teacher_file", "trust_pickle", "rounds", "finetune_steps")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML file with any of the options below (flags given "
                                    "override it; keys: docs/config.md)")
    p.add_argument("--algo", help="ppo, a2c, dqn, sac, ddpg or td3 (default ppo)")
    p.add_argument("--task", "--env", dest="task",
                   help="cartpole, pendulum, minigrid-empty, minigrid-doorkey, walker2d, hopper "
                        "(MuJoCo, rendered on MUJOCO_GL=egl), or the Gymnasium id of one "
                        "(CartPole-v1, ...) (default cartpole)")
    p.add_argument("--encoder", help="miniconv-4, miniconv-16 or nature-cnn")
    p.add_argument("--steps", type=int, help="environment steps (default 20000)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--out", help="output directory (default runs/train)")
    p.add_argument("--n-envs", dest="n_envs", type=int, help="parallel envs for on-policy algos")
    p.add_argument("--no-progress", dest="progress", action="store_const", const=False)
    p.add_argument("--force", action="store_true", help="write over an earlier run in --out")
    p.add_argument("--filter", choices=("nearest", "area"),
                   help="downscaling filter of the preprocess (default nearest)")
    p.add_argument("--crop", action="store_const", const=True,
                   help="crop the task's window before downscaling (recorded for export)")
    p.add_argument("--first-conv", dest="first_conv", choices=("auto", "one", "two"),
                   help="MiniConv's first conv: one or two output columns per pass, or auto "
                        "(measured once per machine; default auto)")
    p.add_argument("--critic", choices=("pixels", "state"),
                   help="state: PPO/A2C with a privileged critic (the value network sees the "
                        "task's true state, the actor only pixels; the run files hold the "
                        "actor, as a plain run's; default pixels)")
    d = p.add_argument_group(
        "learning from a privileged teacher",
        "--teacher state takes a teacher on the task's true state (cartpole: a linear "
        "controller robust to noisy observations; pendulum, walker2d, hopper: SAC, trained; "
        "MuJoCo's state is its qpos/qvel observation; minigrid-empty, minigrid-doorkey: a "
        "planner on the full grid, not trained), then distils it into "
        "the pixel policy with DAgger (the student's own visited frames, labelled with the "
        "teacher's actions, its features also regressing the state); --steps is then the "
        "labelled pixel steps over all rounds. The run files are those of a plain run, plus "
        "the teacher (teacher.json: CartPole's linear teacher or the planner; teacher.zip: an "
        "SB3 one).")
    d.add_argument("--teacher", help="state: a teacher that sees the environment's state")
    d.add_argument("--teacher-steps", dest="teacher_steps", type=int,
                   help="most steps to train the teacher; it stops at its task's target return "
                        "(default 100000)")
    d.add_argument("--teacher-file", dest="teacher_file",
                   help="the teacher an earlier --teacher state run of the same task saved "
                        "(its teacher.zip or teacher.json), used instead of training one")
    add_trust_pickle(d, "let --teacher-file be SB3's teacher.zip with no teacher.json + "
                        "teacher.safetensors beside it", default=None)
    d.add_argument("--dagger-rounds", dest="rounds", type=int,
                   help="DAgger rounds; beta, the teacher's share of actions, is 1 in the first "
                        "and halves each round (default 6)")
    d.add_argument("--finetune-steps", dest="finetune_steps", type=int,
                   help="RL steps (--algo) from the distilled weights afterwards (default 0)")


def run(args: argparse.Namespace) -> int:
    from trainer.config import config_from
    from trainer.training import TrainConfig, summary_line

    cfg = config_from(TrainConfig, args)
    cfg.validate()
    if args.teacher is not None:
        if args.critic is not None:
            raise ValueError("--critic and --teacher: choose one (the distilled student has no "
                             "critic to train)")
        return _distill(cfg, args)
    if any(getattr(args, k) is not None for k in TEACHER_OPTIONS):
        raise ValueError("--teacher-steps, --teacher-file, --trust-pickle, --dagger-rounds and "
                         "--finetune-steps need --teacher state")
    from trainer.privileged import train_with_critic

    model, out = train_with_critic(cfg, force=args.force, critic=args.critic or "pixels")
    print(f"saved {out}/model.zip" + (f" and {out}/encoder.json" if cfg.encoder != "nature-cnn"
                                      else ""))
    if cfg.tensorboard:
        print(f"TensorBoard logs in {out}/tb (tensorboard --logdir {out}/tb)")
    print(summary_line(model, cfg))
    return 0


def _distill(cfg: TrainConfig, args: argparse.Namespace) -> int:
    from trainer.distill import DistillConfig, distill, summary_line, teacher_file

    given = {k: getattr(args, k) for k in TEACHER_OPTIONS if getattr(args, k) is not None}
    dcfg = DistillConfig(teacher=args.teacher, filter=cfg.filter, crop=cfg.crop, **given)
    dcfg.validate(cfg)
    result = distill(cfg, dcfg, force=args.force)
    out = result.out
    print(f"saved {out}/model.zip, {out}/encoder.json and the teacher in "
          f"{out}/{teacher_file(cfg.task)}")
    if cfg.tensorboard:
        print(f"TensorBoard logs in {out}/tb (tensorboard --logdir {out}/tb)")
    print(summary_line(result, cfg, dcfg))
    return 0
