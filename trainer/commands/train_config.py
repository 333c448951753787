"""TOML configs for subcommands: a file's keys fill a dataclass, flags given override them.

The keys of each command's file are declared once (with :mod:`device.schema`), so a file is
checked — unknown keys, types, ranges — before anything runs, and docs/config.md is generated
from the same declaration.
"""

from __future__ import annotations

import argparse
from typing import TypeVar

from device.schema import Bool, Float, Int, Schema, Str, Table, load_with_args, table_of
from trainer.library.encoder_tuning import FIRST_CONV_CHOICES
from trainer.library.training import ALGORITHMS, TrainConfig

T = TypeVar("T")

TRAIN_SCHEMA = Schema(
    "train",
    table_of(
        TrainConfig,
        "Every key is also a flag of `pinfactory train` (`n_envs` is `--n-envs`); a flag "
        "given overrides the file.",
        kinds={
            "algo": Str(ALGORITHMS), "task": Str(min_len=1), "encoder": Str(min_len=1),
            "steps": Int(1), "seed": Int(0, 2**32 - 1), "out": Str(min_len=1),
            "features_dim": Int(1), "n_envs": Int(1), "buffer_size": Int(1),
            "learning_rate": Float(0, lo_open=True), "progress": Bool(), "tensorboard": Bool(),
            "filter": Str(("nearest", "area")), "crop": Bool(),
            "first_conv": Str(FIRST_CONV_CHOICES),
        },
        docs={
            "algo": "Stable-Baselines3 algorithm",
            "task": "pixel task: cartpole, pendulum, minigrid-empty, minigrid-doorkey, walker2d, "
                    "hopper, or its Gymnasium id (CartPole-v1, ...)",
            "encoder": "miniconv-4, miniconv-16 or nature-cnn",
            "steps": "environment steps", "seed": "random seed",
            "out": "output directory", "features_dim": "encoder output features",
            "n_envs": "parallel environments (on-policy algorithms)",
            "buffer_size": "replay buffer size (off-policy algorithms)",
            "learning_rate": "unset: the algorithm's default", "progress": "show a progress bar",
            "tensorboard": "write TensorBoard logs to OUT/tb",
            "filter": "downscaling filter of the preprocess: nearest, or area (the mean of each "
                      "output texel's box; keeps thin objects)",
            "crop": "crop the task's window (trainer.library.pixel_envs.TASK_CROPS) before downscaling; "  # noqa: E501
                    "recorded in the run, so export gives the device the same crop",
            "first_conv": "MiniConv's first conv: one or two output columns per pass (the same "
                          "values), or auto: whichever is faster, measured once per machine "
                          "and shape (under a second) and kept in "
                          "$XDG_CACHE_HOME/pinfactory/encoder_tuning.json (else ~/.cache)",
        },
    ),
    "`pinfactory train --config FILE`: one training run."
)

# the dataclass each command builds -> its table
_TABLES: dict[type, Table] = {TrainConfig: TRAIN_SCHEMA.table}


def config_from(cls: type[T], args: argparse.Namespace) -> T:
    """Build `cls` from `args.config` (optional TOML, checked against its schema) overlaid with
    the flags of `args` that were given (not None); ConfigError naming the file or key."""
    return load_with_args(_TABLES[cls], getattr(args, "config", None), args)
