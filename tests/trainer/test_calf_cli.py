"""`pinfactory calf` argument handling: parsing, validation messages, a light import."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from trainer.commands import calf


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    calf.add_arguments(p)
    return p.parse_args(argv)


def test_train_defaults_parse() -> None:
    args = parse(["train", "--regime", "full", "--out", "x", "--seeds", "0", "1", "2"])
    assert (args.regime, args.env, args.seeds, args.steps) == ("full", "cartpole", [0, 1, 2],
                                                                150_000)
    calf.validate(args)


def test_set_overrides_ppo_settings_with_their_types() -> None:
    args = parse(["train", "--regime", "full", "--out", "x", "--set", "n_epochs=10",
                  "--set", "learning_rate=1e-4"])
    calf.validate(args)
    overrides = calf.parse_overrides(args.set)
    assert overrides == {"n_epochs": 10, "learning_rate": 1e-4}
    assert isinstance(overrides["n_epochs"], int)


def test_tunable_settings_are_the_trainers() -> None:
    from trainer.lab.calf.calf_envs import env_spec
    from trainer.lab.calf.calf_training import hyperparameters

    for name in ("cartpole", "doorkey"):
        assert set(calf._TUNABLE) <= set(hyperparameters(env_spec(name)))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--regime", "wifi", "--out", "x"], "--regime='wifi' is not one of"),
        (["train", "--regime", "full", "--env", "pong", "--out", "x"], "--env='pong'"),
        (["train", "--regime", "full", "--steps", "0", "--out", "x"],
         "--steps=0 is outside the allowed range [1, 10000000]"),
        (["train", "--regime", "full", "--seeds", "1", "1", "--out", "x"], "repeats a seed"),
        (["train", "--regime", "full", "--seeds", "-3", "--out", "x"], "--seeds=-3"),
        (["train", "--regime", "full", "--set", "n_epoch=4", "--out", "x"],
         "--set='n_epoch=4' must be KEY=VALUE with KEY one of"),
        (["train", "--regime", "full", "--set", "n_epochs=4.5", "--out", "x"],
         "--set n_epochs='4.5' is not an integer"),
        (["train", "--regime", "full", "--set", "gamma=1.5", "--out", "x"],
         "--set gamma=1.5 is outside the allowed range [0.0, 1.0]"),
        (["eval", "d", "--episodes", "0"], "--episodes=0 is outside the allowed range"),
        (["eval", "d", "--rt-max-steps", "0"], "--rt-max-steps=0"),
        (["eval", "d", "--modes", "sim-mars"], "--modes='sim-mars' is not one of"),
        (["eval", "d", "--transport", "quic"], "--transport='quic'"),
        (["eval", "d", "--actions", "best"], "--actions='best' is not one of greedy, sampled"),
    ],
)
def test_bad_arguments_name_field_value_and_limit(argv: list[str], needle: str) -> None:
    with pytest.raises(ValueError) as err:
        calf.run(parse(argv))
    assert needle in str(err.value)


def test_eval_of_a_missing_directory_is_a_value_error(tmp_path) -> None:
    with pytest.raises(ValueError, match="is not a directory"):
        calf.run(parse(["eval", str(tmp_path / "nope")]))
    with pytest.raises(ValueError, match="holds no trained runs"):
        calf.run(parse(["eval", str(tmp_path), "--rt-episodes", "0"]))


def test_subcommand_is_required() -> None:
    with pytest.raises(SystemExit):
        parse([])


def test_module_import_is_light() -> None:
    code = ("import sys, argparse; from trainer.commands import calf; "
            "calf.add_arguments(argparse.ArgumentParser()); "
            "print(any(m in sys.modules for m in ('torch', 'stable_baselines3', 'gymnasium')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_cli_choices_match_the_training_module() -> None:
    # the command keeps its own copies so that building the parser stays light
    from trainer.lab.calf.calf_training import PLAN_CREDITS
    from trainer.lab.calf.policy import ACTION_CHOICES
    from trainer.library.net.names import REGIMES as TRAIN_REGIMES

    assert calf._REGIMES == TRAIN_REGIMES and calf._PLAN_CREDITS == PLAN_CREDITS
    assert calf._ACTIONS == ACTION_CHOICES
