"""CartPole's linear teacher (random search under observation noise) and the state-regression
loss the student's features are trained with."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from trainer.lab.distillation.linear_teacher import (
    LinearTeacher,
    episode_return,
    train_linear_teacher,
)
from trainer.lab.distillation.state_distill import STATE_TEACHERS, Dataset, imitation_and_state_loss


def test_random_search_finds_a_teacher_that_balances_with_noisy_observations(tmp_path):
    recipe = STATE_TEACHERS["cartpole"]
    teacher, score, steps = train_linear_teacher(recipe.env_id, recipe.kwargs["noise"],
                                                 recipe.target, max_steps=400_000, seed=0)
    assert score == 500.0 and steps <= 400_000 + 32 * 500
    env = gym.make(recipe.env_id)
    rng = np.random.default_rng(1)
    clean = [episode_return(env, teacher.gains, np.zeros(4), rng, 10_000 + i) for i in range(5)]
    # half the training noise, on seeds it never saw: still the maximum
    noisy = [episode_return(env, teacher.gains, 0.5 * np.asarray(recipe.kwargs["noise"]), rng,
                            20_000 + i) for i in range(5)]
    assert clean == [500.0] * 5 and np.mean(noisy) >= 475
    teacher.save(tmp_path / "teacher.json")
    again = LinearTeacher.load(tmp_path / "teacher.json")
    states = np.random.default_rng(2).normal(size=(50, 4)).astype(np.float32)
    np.testing.assert_array_equal(again.predict(states)[0], teacher.predict(states)[0])
    assert set(teacher.predict(states)[0].tolist()) == {0, 1}


def test_a_budget_too_small_to_balance_stops_at_the_budget():
    _, score, steps = train_linear_teacher("CartPole-v1", (0.06, 0.6, 0.06, 0.6), 500.0,
                                           max_steps=500, seed=0)
    assert steps < 500 + 32 * 500 and score < 500


def test_the_state_loss_trains_a_probe_on_the_features_and_only_adds_to_the_loss():
    from trainer.library.training import TrainConfig, build_model

    cfg = TrainConfig(out="/nonexistent", n_envs=1, tensorboard=False)
    policy = build_model(cfg).policy
    probe = torch.nn.Linear(policy.features_dim, 4)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.integers(0, 256, (8, 9, 84, 84), np.uint8)).float()
    targets = torch.eye(2)[torch.from_numpy(rng.integers(0, 2, 8))]
    states = torch.from_numpy(rng.normal(size=(8, 4)).astype(np.float32))
    imitation, total = imitation_and_state_loss(policy, probe, obs, targets, states, True, 1.0)
    off, off_total = imitation_and_state_loss(policy, probe, obs, targets, states, True, 0.0)
    assert torch.equal(imitation, off) and torch.equal(off, off_total)
    assert total.item() > imitation.item()
    total.backward()
    assert probe.weight.grad.abs().sum() > 0
    first = policy.features_extractor.encoder.layers[0].conv.weight
    assert first.grad is not None and first.grad.abs().sum() > 0


def test_the_dataset_standardises_the_states_it_holds():
    data = Dataset(10, (9, 4, 4), (2,), 4)
    states = np.arange(24, dtype=np.float32).reshape(6, 4)
    data.add(np.zeros((6, 9, 4, 4), np.uint8), np.zeros((6, 2), np.float32), states)
    mean, std = data.state_scale()
    assert data.size == 6
    np.testing.assert_allclose(mean, states.mean(0))
    np.testing.assert_allclose(std, states.std(0))
    assert Dataset(4, (1,), (1,), 2).states.shape == (4, 2)


@pytest.mark.parametrize("weight", [-1.0])
def test_a_negative_state_loss_is_refused(weight):
    from trainer.lab.distillation.state_distill import DistillConfig
    from trainer.library.training import TrainConfig

    with pytest.raises(ValueError, match=r"state_loss = -1.0: must be >= 0"):
        DistillConfig(state_loss=weight).validate(TrainConfig())
