"""`pinfactory train`: train a pixel policy and save the model, encoder and head weights.

Its flags are made from the ``train`` config schema (`trainer.commands.train_config.TRAIN_SCHEMA`):
one per key, so a key cannot lack its flag. Only the spellings (`ALIASES`), the help where the key's
doc is not enough (`HELP`) and the argparse-checked choices (`CHOICES`) are written here.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from device.schema import GIVEN, Bool, Float, Int, Str, Table, flags_from_schema, read_toml
from trainer.commands.options import add_trust_pickle

if TYPE_CHECKING:
    from trainer.library.training import TrainConfig

# the `DistillConfig` fields the command line sets, each only with --teacher state
TEACHER_OPTIONS = ("teacher_steps", "teacher_file", "trust_pickle", "rounds", "finetune_steps",
                   "augment")
# flag spellings other than --key-name (every one a name of the same key)
ALIASES = {"task": ("--task", "--env")}
# keys whose flags argparse checks against the kind's choices (TrainConfig.validate the rest)
CHOICES = ("filter", "first_conv")
# help that says more than the key's doc in docs/config.md
HELP = {
    "algo": "ppo, a2c, dqn, sac, ddpg or td3",
    "task": "cartpole, pendulum, minigrid-empty, minigrid-doorkey, walker2d, hopper (MuJoCo, "
            "rendered on MUJOCO_GL=egl), or the Gymnasium id of one (CartPole-v1, ...)",
    "steps": "environment steps (with --resume: the total, the run's own unless given)",
    "n_envs": "parallel envs for on-policy algos",
    "progress": "show a progress bar",
    "filter": "downscaling filter of the preprocess",
    "crop": "crop the task's window before downscaling (recorded for export)",
    "first_conv": "MiniConv's first conv: one or two output columns per pass, or auto "
                  "(measured once per machine)",
}


def add_config_flags(p: argparse.ArgumentParser, table: Table) -> None:
    """One flag per key of ``table`` (booleans as ``--key`` / ``--no-key``), with the schema's
    defaults and a record of the flags given (`device.schema.flags_from_schema`)."""
    for key in table.keys:
        kind = key.kind
        kwargs: dict[str, Any] = {"dest": key.name, "help": HELP.get(key.name, key.doc)}
        if isinstance(kind, Bool):  # the help formatter shows no boolean's default
            kwargs["action"] = argparse.BooleanOptionalAction
            kwargs["help"] += f" (default: {'on' if key.default else 'off'})"
        elif isinstance(kind, Int):
            kwargs.update(type=int, metavar="N")
        elif isinstance(kind, Float):
            kwargs.update(type=float, metavar="X")
        elif isinstance(kind, Str):
            if key.name in CHOICES and kind.choices:
                kwargs["choices"] = kind.choices
        else:
            raise TypeError(f"train key {key.name}: no flag for a {kind.type_name}")
        p.add_argument(*ALIASES.get(key.name, ("--" + key.name.replace("_", "-"),)), **kwargs)
    flags_from_schema(p, table)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from trainer.commands.train_config import TRAIN_SCHEMA

    p.add_argument("--config", help="TOML file with any of the options below (flags given "
                                    "override it; keys: docs/config.md)")
    add_config_flags(p, TRAIN_SCHEMA.table)
    p.add_argument("--force", action="store_true", help="write over an earlier run in --out")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue the run in RUN_DIR (interrupted, or to a larger --steps) "
                        "from its latest checkpoint, with its config; flags may change only "
                        "--steps, --eval-every, --eval-episodes, --checkpoint-every, "
                        "--progress and --tensorboard")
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
    d.add_argument("--augment", metavar="LIST", nargs="?", const="default",
                   help="capture augmentation: 'default' (shift, range, gamma, gain, noise; "
                        "--augment alone) or a comma-separated list of those and repeat, drop")


def given_keys(args: argparse.Namespace) -> set[str]:
    """The config keys the user gave, by flag or in --config FILE."""
    from trainer.commands.train_config import TRAIN_SCHEMA

    names = set(getattr(args, GIVEN, ()))
    if getattr(args, "config", None):
        names |= set(read_toml(args.config)) & set(TRAIN_SCHEMA.table.names())
    return names


def run(args: argparse.Namespace) -> int:
    from trainer.commands.train_config import config_from
    from trainer.lab.calf.calf_envs import calf_task_ids
    from trainer.library.task_names import pixel_task
    from trainer.library.training import TrainConfig, resume_config

    cfg = config_from(TrainConfig, args)  # the file and the flags checked
    resumed_distill = None
    if args.resume is not None:
        given = {k: getattr(cfg, k) for k in given_keys(args)}
        cfg = resume_config(args.resume, given)
        args.critic = resumed_critic(args.resume, args.critic)
        resumed_distill = resumed_distillation(args.resume, cfg, args)
        if resumed_distill is not None:
            args.teacher = resumed_distill.teacher
    cfg.task = pixel_task(cfg.task, "task", others=calf_task_ids())  # calf's names as well
    cfg.validate()
    if args.teacher is not None:
        if args.critic not in (None, "pixels") or (args.critic and args.resume is None):
            raise ValueError("--critic and --teacher: choose one (the distilled student has no "
                             "critic to train)")
        return _distill(cfg, args, resumed_distill)
    if any(getattr(args, k) is not None for k in TEACHER_OPTIONS):
        raise ValueError("--teacher-steps, --teacher-file, --trust-pickle, --dagger-rounds, "
                         "--finetune-steps and --augment need --teacher state")
    if args.critic == "state":
        from trainer.lab.distillation.privileged_critic import check_critic

        check_critic("state", cfg)
    return _train(cfg, args)


def resumed_distillation(run: str, cfg: TrainConfig, args: argparse.Namespace) -> Any:
    """The `DistillConfig` of the ``--teacher state`` run --resume continues (None for an RL
    run), from its train.json; teacher options or another --steps are one line."""
    from dataclasses import fields

    from trainer.lab.distillation.state_distill import DistillConfig
    from trainer.library.training import read_record

    record = read_record(run) or {}
    distilled = record.get("distill")
    if not isinstance(distilled, dict):
        if args.teacher is not None:
            raise ValueError(f"--resume {run}: --teacher {args.teacher}, but the run was "
                             "trained without --teacher; leave it out")
        return None
    given = [k for k in ("teacher", *TEACHER_OPTIONS) if getattr(args, k) is not None]
    if given:
        flags = ", ".join("--" + ("dagger-rounds" if k == "rounds" else k.replace("_", "-"))
                          for k in given)
        raise ValueError(f"--resume {run}: {flags}: a resumed distillation keeps its teacher "
                         "and rounds; leave them out")
    if cfg.steps != record.get("steps"):
        raise ValueError(f"--resume {run}: steps = {cfg.steps} (the run's: "
                         f"{record.get('steps')}): a resumed distillation keeps its labelled "
                         "steps; leave --steps out")
    names = {f.name for f in fields(DistillConfig)} - {"teacher_file"}  # the run's own now
    # train.json's distill.rounds are the rounds' statistics; their number is dagger_rounds
    kept = {k: v for k, v in distilled.items() if k in names and k != "rounds"}
    if not isinstance(distilled.get("dagger_rounds"), int):
        raise ValueError(f"--resume {run}: its train.json has no distill.dagger_rounds (a run "
                         "distilled before distillations could be resumed)")
    return DistillConfig(**kept, rounds=distilled["dagger_rounds"])


def resumed_critic(run: str, given: str | None) -> str:
    """The critic of the run --resume continues: its train.json's; a different --critic is one
    line."""
    from trainer.library.training import read_record

    record = read_record(run) or {}
    critic = record.get("critic", "pixels")
    if given is not None and given != critic:
        raise ValueError(f"--resume {run}: --critic {given}, but the run was trained with "
                         f"--critic {critic}; leave --critic out")
    return critic


def _train(cfg: TrainConfig, args: argparse.Namespace) -> int:
    from trainer.library.training import (
        TrainingInterrupted,
        run_training,
        summary_line,
    )

    prog = getattr(args, "_prog", "pinfactory train")
    recipe = None
    if args.critic == "state":
        from trainer.lab.distillation.privileged_critic import STATE_CRITIC

        recipe = STATE_CRITIC
    try:
        result = run_training(cfg, force=args.force, resume=args.resume is not None,
                              recipe=recipe)
    except TrainingInterrupted as exc:
        _interrupted(prog, exc.result, cfg.steps, "step")
        return 130
    out = result.out
    _saved_lines(cfg, out)
    resumed = f", resumed at step {result.resumed_from}" if result.resumed_from else ""
    print(f"trained {result.steps_done} steps in {result.wall_time_s:.1f} s{resumed}")
    _evaluation_lines(out, result.final_eval, result.best, result.checkpoints)
    print(summary_line(result.model, cfg))
    return 0


def _interrupted(prog: str, result: Any, steps: int, unit: str) -> None:
    print(f"{prog}: interrupted at {unit} {result.steps_done} of {steps}; saved the run so "
          f"far in {result.out} (pinfactory train --resume {result.out} continues it)",
          file=sys.stderr)


def _evaluation_lines(out: Any, final_eval: Any, best: Any, checkpoints: Any) -> None:
    from trainer.library.training import BEST, CHECKPOINTS, format_return

    if checkpoints:
        print(f"checkpoints in {out}/{CHECKPOINTS}")
    if final_eval is not None:
        e, b = final_eval, best
        print(f"evaluation: {format_return(e['mean'])} ± {format_return(e['std'])} over "
              f"{e['episodes']} episodes (seeds from {e['seed']}); best "
              f"{format_return(b['mean'])} at step {b['step']}, saved in {out}/{BEST}")


def _saved_lines(cfg: TrainConfig, out: Any) -> None:
    print(f"saved {out}/model.zip" + (f" and {out}/encoder.json" if cfg.encoder != "nature-cnn"
                                      else ""))
    if cfg.tensorboard:
        print(f"TensorBoard logs in {out}/tb (tensorboard --logdir {out}/tb)")


def _distill(cfg: TrainConfig, args: argparse.Namespace, resumed: Any = None) -> int:
    from trainer.lab.distillation.state_distill import (
        DistillConfig,
        distill,
        summary_line,
        teacher_file,
    )
    from trainer.library.training import TrainingInterrupted

    if resumed is None:
        given = {k: getattr(args, k) for k in TEACHER_OPTIONS if getattr(args, k) is not None}
        dcfg = DistillConfig(teacher=args.teacher, filter=cfg.filter, crop=cfg.crop, **given)
    else:
        dcfg = resumed
    dcfg.validate(cfg)
    prog = getattr(args, "_prog", "pinfactory train")
    try:
        result = distill(cfg, dcfg, force=args.force, resume=resumed is not None)
    except TrainingInterrupted as exc:
        _interrupted(prog, exc.result, cfg.steps, "labelled step")
        return 130
    out = result.out
    print(f"saved {out}/model.zip, {out}/encoder.json and the teacher in "
          f"{out}/{teacher_file(cfg.task)}")
    if cfg.tensorboard:
        print(f"TensorBoard logs in {out}/tb (tensorboard --logdir {out}/tb)")
    if result.resumed_from:
        print(f"resumed at labelled step {result.resumed_from}")
    _evaluation_lines(out, result.final_eval, result.best, result.checkpoints)
    print(summary_line(result, cfg, dcfg))
    return 0
