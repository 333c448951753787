"""A command's `--config` schema and its flags name the same options: a key without a flag
(or a flag without a key) would be settable one way only."""

from __future__ import annotations

import argparse

import pytest


def _dests(parser: argparse.ArgumentParser) -> set[str]:
    return {a.dest for a in parser._actions if a.dest not in ("help", "config")}


def test_serve_schema_keys_are_its_options():
    from trainer.commands import serve

    p = argparse.ArgumentParser()
    serve.add_arguments(p)
    assert _dests(p) - {"_flags_given"} == set(serve.SERVE_SCHEMA.table.names())


def test_calf_train_schema_keys_are_its_flags():
    from trainer.commands import calf

    p = argparse.ArgumentParser()
    calf.add_arguments(p)
    train = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    parser = train.choices["train"]
    assert _dests(parser) - {"_flags_given"} == set(calf.TRAIN_SCHEMA.table.names())


@pytest.mark.parametrize("flag", ["--filter", "--crop"])
def test_train_preprocess_flags_have_schema_keys(flag):
    from trainer.commands.train_config import TRAIN_SCHEMA

    assert flag.lstrip("-") in TRAIN_SCHEMA.table.names()


def _train_parser() -> argparse.ArgumentParser:
    from device.command_line import ArgumentParser
    from trainer.commands import train

    p = ArgumentParser(prog="pinfactory train")
    train.add_arguments(p)
    return p


def test_every_train_schema_key_is_a_flag():
    """`pinfactory train`'s flags are made from its schema: each key has one, named after it."""
    from trainer.commands.train_config import TRAIN_SCHEMA

    p = _train_parser()
    flags = {a.dest: a.option_strings for a in p._actions if a.option_strings}
    for key in TRAIN_SCHEMA.table.names():
        assert "--" + key.replace("_", "-") in flags.get(key, ()), key


@pytest.mark.parametrize("argv, values", [
    # the keys docs/config.md named as flags before they were
    (["--learning-rate", "0.001", "--features-dim", "64", "--buffer-size", "500",
      "--no-tensorboard"],
     {"learning_rate": 0.001, "features_dim": 64, "buffer_size": 500, "tensorboard": False}),
    # every earlier spelling still works
    (["--env", "CartPole-v1", "--n-envs", "2", "--no-progress", "--crop", "--filter", "area",
      "--first-conv", "one"],
     {"task": "CartPole-v1", "n_envs": 2, "progress": False, "crop": True, "filter": "area",
      "first_conv": "one"}),
    (["--eval-every", "1000", "--eval-episodes", "5", "--checkpoint-every", "2000"],
     {"eval_every": 1000, "eval_episodes": 5, "checkpoint_every": 2000}),
])
def test_train_flags_set_their_keys(argv, values):
    from trainer.commands.train_config import config_from
    from trainer.library.training import TrainConfig

    args = _train_parser().parse_args(argv)
    cfg = config_from(TrainConfig, args)
    assert {k: getattr(cfg, k) for k in values} == values
    untouched = TrainConfig()
    for k in set(TrainConfig.__dataclass_fields__) - set(values):
        assert getattr(cfg, k) == getattr(untouched, k), k


def test_train_flags_override_the_config_file(tmp_path):
    from trainer.commands.train_config import config_from
    from trainer.library.training import TrainConfig

    path = tmp_path / "train.toml"
    path.write_text('learning_rate = 0.01\nfeatures_dim = 32\ntensorboard = false\n')
    args = _train_parser().parse_args(["--config", str(path), "--features-dim", "48"])
    cfg = config_from(TrainConfig, args)
    assert (cfg.learning_rate, cfg.features_dim, cfg.tensorboard) == (0.01, 48, False)
