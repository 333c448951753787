"""Training regimes, environment specs and training runs."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from trainer.lab.calf.calf_envs import ENV_SPECS, env_spec, make_env
from trainer.lab.calf.calf_training import CalfTrainConfig, load_run_config, training_edges
from trainer.lab.calf.virtual_clock import NetworkDelay
from trainer.library.net import ConstantDelay, NoLoss, NormalDelay, preset
from trainer.library.net.names import REGIMES
from trainer.library.net.presets import regime


def test_each_regime_builds_its_links() -> None:
    for name in REGIMES:
        edges = training_edges(name, 4)
        assert len(edges) == 4
    base = training_edges("baseline", 1)[0].uplink
    assert isinstance(base.delay, ConstantDelay) and base.delay.ms == 0
    assert isinstance(base.loss, NoLoss)
    # Regime figures are round trips, split evenly over uplink and downlink.
    assert training_edges("delay-only", 1)[0].uplink.delay == ConstantDelay(25.0)
    assert training_edges("stochastic", 1)[0].uplink.delay == NormalDelay(0.0, 40.0 / 2**0.5)
    assert training_edges("loss-only", 1)[0].uplink.loss.loss_rate == pytest.approx(
        1 - 0.9**0.5)


def test_full_regime_mixes_links_with_degraded_wifi_most() -> None:
    edges = training_edges("full", 8)
    degraded = preset("wifi-degraded")
    assert sum(e == degraded for e in edges) == 4
    assert preset("wifi-normal") in edges and preset("ethernet-clean") in edges


def test_unknown_regime_and_bad_config_are_rejected() -> None:
    with pytest.raises(ValueError, match="regime='wifi'"):
        training_edges("wifi", 1)
    with pytest.raises(ValueError, match="steps=0"):
        CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=0)
    with pytest.raises(ValueError, match="env='pong'"):
        CalfTrainConfig(env="pong", regime="full", seed=0, steps=10)


def base_task(env: gym.Env) -> gym.Env:
    """The task under the virtual-clock stack (what runs on the edge device)."""
    while not isinstance(env, NetworkDelay):
        env = env.env
    return env.env


@pytest.mark.parametrize("name", sorted(ENV_SPECS))
def test_env_observation_carries_the_augmentation(name: str) -> None:
    spec = env_spec(name)
    env = make_env(spec, preset("wifi-degraded"))
    obs, _ = env.reset(seed=3)
    base = int(np.prod(base_task(env).observation_space.shape))
    n_act = int(base_task(env).action_space.n)
    expected = base * spec.frame_stack + n_act * spec.action_history + int(spec.age_feature)
    assert obs.shape == (expected,) and env.observation_space.contains(obs)
    obs, *_ = env.step(1)
    assert obs[base * spec.frame_stack:][:n_act * spec.action_history].sum() == 1.0


def test_plan_credit_is_checked_and_older_runs_credited_whole_plans(tmp_path) -> None:
    with pytest.raises(ValueError, match="plan_credit='some' is not one of acted, whole"):
        CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=10, action_schedule_ms=160,
                        plan_length=10, plan_credit="some")
    cfg = CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=10, action_schedule_ms=160,
                          plan_length=10)
    assert cfg.credits_acted_entries
    plain = CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=10)
    assert not plain.credits_acted_entries
    old = {"env": "cartpole", "regime": "full", "seed": 0, "steps": 10,
           "action_schedule_ms": 160.0, "plan_length": 10}
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert load_run_config(tmp_path).plan_credit == "whole"


def test_a_recurrent_policy_credits_whole_plans() -> None:
    cfg = CalfTrainConfig(env="doorkey", regime="full", seed=0, steps=10, action_schedule_ms=200,
                          plan_length=3)
    assert cfg.plan_credit == "whole" and not cfg.credits_acted_entries
    with pytest.raises(ValueError, match="plan_credit='acted' needs a feed-forward policy"):
        CalfTrainConfig(env="doorkey", regime="full", seed=0, steps=10, action_schedule_ms=200,
                        plan_length=3, plan_credit="acted")


def test_doorkey_uses_the_thesis_five_actions() -> None:
    env = make_env(env_spec("doorkey"), preset("ethernet-clean"))
    assert env.action_space.n == 5
    subset = base_task(env)
    assert [subset.action(i) for i in range(5)] == [0, 1, 2, 3, 5]  # no drop, no done
    with pytest.raises(ValueError, match=r"actions=\(0, 9\) must be a non-empty subset"):
        type(subset)(subset.env, (0, 9))


def test_doorkey_trains_every_map_behind_every_link_and_evaluates_on_8x8() -> None:
    spec = env_spec("doorkey")
    cfg = CalfTrainConfig(env="doorkey", regime="full", seed=0, steps=10)
    assert cfg.n_envs == 12 and CalfTrainConfig(env="cartpole", regime="full", seed=0,
                                                steps=10).n_envs == 8
    edges = training_edges("full", cfg.n_envs, spec.full_mixture)
    assert regime("baseline") in edges and preset("ethernet-clean") not in edges
    pairs = {(spec.training_map(i), repr(edges[i])) for i in range(cfg.n_envs)}
    assert len(pairs) == len(spec.training_maps) * len({repr(e) for e in edges}) == 9
    assert make_env(spec, preset("ethernet-clean")).unwrapped.spec.id == spec.gym_id
    assert spec.gym_id == "MiniGrid-DoorKey-8x8-v0"


def test_checkpoints_are_runs_that_eval_finds_only_by_name(tmp_path) -> None:
    from trainer.lab.calf.calf_training import train_calf
    from trainer.lab.calf.evaluate import find_runs

    cfg = CalfTrainConfig(env="cartpole", regime="baseline", seed=0, steps=256, n_envs=2,
                          hyperparameters={"n_steps": 32})
    train_calf(cfg, tmp_path / "run", progress=False, checkpoint_every=128)
    saved = sorted((tmp_path / "run" / "checkpoints").iterdir())
    assert [p.name for p in saved] == ["steps128", "steps256"]
    assert [load_run_config(p).steps for p in saved] == [128, 256]
    assert load_run_config(tmp_path / "run").steps == 256
    assert find_runs(tmp_path) == [tmp_path / "run"]
    assert find_runs(saved[0]) == [saved[0]]


def test_training_continues_from_a_run_with_its_own_regime(tmp_path) -> None:
    import torch

    from trainer.lab.calf.calf_training import train_calf

    first = CalfTrainConfig(env="cartpole", regime="baseline", seed=0, steps=64, n_envs=1,
                            hyperparameters={"n_steps": 64})
    train_calf(first, tmp_path / "first", progress=False)
    # two rollouts: the learning rate anneals to 0 by the last one's update
    more = CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=128, n_envs=1,
                           hyperparameters={"n_steps": 64}, init_from=str(tmp_path / "first"))
    train_calf(more, tmp_path / "more", progress=False, checkpoint_every=64)
    saved = json.loads((tmp_path / "more" / "config.json").read_text())
    assert saved["steps"] == 192 and saved["initial_steps"] == 64
    # checkpoints are named, like the config, by the steps of both runs
    assert sorted(p.name for p in (tmp_path / "more" / "checkpoints").iterdir()) == [
        "steps128", "steps192"]
    assert load_run_config(tmp_path / "more").init_from == str(tmp_path / "first")

    from stable_baselines3 import PPO

    a, b = (PPO.load(tmp_path / d / "model.zip").policy.state_dict() for d in ("first", "more"))
    assert a.keys() == b.keys() and any(not torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="trained env='cartpole', not env='doorkey'"):
        bad = CalfTrainConfig(env="doorkey", regime="full", seed=0, steps=64,
                              init_from=str(tmp_path / "first"))
        train_calf(bad, tmp_path / "bad", progress=False)
    with pytest.raises(ValueError, match="is not a trained run"):
        bad = CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=64,
                              init_from=str(tmp_path / "none"))
        train_calf(bad, tmp_path / "bad", progress=False)


def test_plan_policies_continue_too(tmp_path) -> None:
    from trainer.lab.calf.calf_training import train_calf

    cfg = CalfTrainConfig(env="cartpole", regime="full", seed=0, steps=64, n_envs=1,
                          action_schedule_ms=40, plan_length=3, hyperparameters={"n_steps": 64})
    train_calf(cfg, tmp_path / "first", progress=False)
    train_calf(CalfTrainConfig(**(vars(cfg) | {"init_from": str(tmp_path / "first")})),
                   tmp_path / "more", progress=False)
    saved = json.loads((tmp_path / "more" / "config.json").read_text())
    assert saved["algo"] == "PlanPPO" and saved["steps"] == 128
