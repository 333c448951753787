"""Plan training that credits the entries that acted: which entries acted, by hand-checkable
ticks; the masked log-probability; a saved model loads as a plain PPO."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from tests.trainer.test_calf_shim import P, shim
from trainer.lab.calf.calf_envs import env_spec, make_env
from trainer.lab.calf.plan_ppo import ActedEntries, PlanPPO
from trainer.library.net import ConstantDelay, LinkModel, TraceLoss
from trainer.library.net.presets import preset
from trainer.library.sb3_logs import without_stray_logs

SCHEDULE = 4  # ticks
PLAN = 3


def rollout(steps: int, downlink: LinkModel | None = None, horizon: int = 1000):
    """One environment: uplink 2 periods, downlink 1 period unless given; ``steps`` steps."""
    def make():
        env = shim(LinkModel(ConstantDelay(2 * P)), downlink or LinkModel(ConstantDelay(P)),
                   action_schedule_ms=SCHEDULE * P, plan_length=PLAN)
        env.env.horizon = horizon
        return env

    venv = ActedEntries(DummyVecEnv([make]), SCHEDULE, P)
    venv.reset()
    venv.start_rollout()
    for _ in range(steps):
        venv.step(np.zeros((1, PLAN), dtype=np.int64))
    return venv


def test_each_decision_is_credited_with_the_entries_that_acted() -> None:
    # Decision k sees the observation of tick k - 2 (uplink of 2 periods), so decisions 1 and 2
    # are on the reset observation and not sent; decision k >= 3 plans ticks k + 2 .. k + 4
    # and arrives a period early, so each tick T is entry 0 of decision T - 2. The starter
    # covers ticks 0..2; ticks 3 and 4 (decisions 1 and 2) hold its last entry.
    venv = rollout(12)
    raw = np.stack(venv.acted)[:, 0]
    assert raw[0].tolist() == [True, True, True]
    assert not raw[1:3].any()
    assert raw[3:10].tolist() == [[True, False, False]] * 7
    # decisions 10 and 11 plan ticks 12 and 13, not reached yet: nothing recorded ...
    assert not raw[10:].any()
    # ... and entry 0 is assumed to act
    assert venv.acted_mask()[10:, 0].tolist() == [[True, False, False]] * 2


def test_a_lost_plan_credits_the_entry_of_the_plan_before_it() -> None:
    # the downlink loses its third packet: decision 5's plan (decisions 3, 4, 5 are sent)
    lost = TraceLoss((False, False, True) + (False,) * 30, offset=0)
    acted = np.stack(rollout(12, LinkModel(ConstantDelay(P), lost)).acted)[:, 0]
    assert acted[4].tolist() == [True, True, False]  # tick 7 fell back to decision 4
    assert acted[5].tolist() == [False, False, False]
    assert acted[6].tolist() == [True, False, False]


def test_decisions_for_ticks_after_the_episode_are_not_credited() -> None:
    # an episode of 9 ticks (0..8): decisions 7 and 8 plan ticks 9 and 10, which never come
    venv = rollout(12, horizon=9)
    mask = venv.acted_mask()[:, 0]
    assert mask[3:7].tolist() == [[True, False, False]] * 4
    assert not mask[7:9].any()
    assert mask[9].tolist() == [True, True, True]  # the next episode's starter


def test_masked_log_probability_counts_acted_entries_only() -> None:
    spec = env_spec("cartpole")
    venv = ActedEntries(DummyVecEnv([lambda: make_env(spec, preset("wifi-degraded"),
                                                      action_schedule_ms=160.0, plan_length=10)]),
                        8, spec.period_ms)
    model = PlanPPO(venv, n_steps=32, batch_size=32, seed=0, device="cpu")
    obs = th.as_tensor(np.stack([venv.observation_space.sample() for _ in range(3)]))
    plans = th.as_tensor(np.random.default_rng(0).integers(0, 2, (3, 10)), dtype=th.float32)
    acted = th.zeros((3, 10), dtype=th.bool)
    acted[0, 0] = True
    acted[1, :3] = True
    marked = th.where(acted, plans, plans + 2)
    _, log_prob, _ = model.policy.evaluate_actions(obs, marked)
    per_entry = th.stack([d.log_prob(a) for d, a in zip(
        model.policy.get_distribution(obs).distribution, plans.long().unbind(1), strict=True)], 1)
    assert th.allclose(log_prob, (per_entry * acted).sum(1))
    assert log_prob[2].item() == 0.0


def test_plan_ppo_learns_and_saves_a_model_that_loads_as_ppo(tmp_path) -> None:
    spec = env_spec("cartpole")
    venv = ActedEntries(DummyVecEnv([lambda: make_env(spec, preset("wifi-degraded"),
                                                      action_schedule_ms=160.0, plan_length=10)]
                                    * 2), 8, spec.period_ms)
    model = without_stray_logs(PlanPPO(venv, n_steps=64, batch_size=64, n_epochs=2, seed=0,
                                       device="cpu"))
    model.learn(256)
    buf = model.rollout_buffer
    # some entries did not act (flagged by the offset), and some did
    assert (buf.actions >= 2).any() and (buf.actions < 2).any()
    model.save(tmp_path / "model.zip")
    loaded = PPO.load(tmp_path / "model.zip", device="cpu")
    action, _ = loaded.predict(venv.observation_space.sample(), deterministic=True)
    assert action.shape == (10,) and set(action.tolist()) <= {0, 1}


def test_plan_ppo_refuses_an_unwrapped_environment() -> None:
    spec = env_spec("cartpole")
    venv = DummyVecEnv([lambda: make_env(spec, preset("wifi-degraded"),
                                         action_schedule_ms=160.0, plan_length=10)])
    with pytest.raises(ValueError, match="not wrapped in ActedEntries"):
        PlanPPO(venv)
