"""Virtual-clock wrappers: hand-checkable timing, loss, reordering, seeding, SB3 compatibility,
and the composed stack against the recorded behaviour of the single-wrapper shim it replaced."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from tests.trainer.calf_reference import CASES, REFERENCE, record
from trainer.lab.calf.augment import ActionHistory, FrameStack, ObservationAge, ScheduledActions
from trainer.lab.calf.virtual_clock import NetworkDelay, virtual_clock
from trainer.library.net import (
    Bandwidth,
    BernoulliLoss,
    ConstantDelay,
    EdgeModel,
    LinkModel,
    TraceDelay,
    TraceLoss,
    preset,
    regime,
)
from trainer.library.sb3_logs import without_stray_logs

P = 20.0  # control period, ms


class CounterEnv(gym.Env):
    """Observation = number of steps taken; records every action it applies."""

    def __init__(self, horizon: int = 1000, n_actions: int = 3) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.action_space = spaces.Discrete(n_actions)
        self.horizon = horizon
        self.applied: list[int] = []
        self.k = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.k = 0
        self.applied = []
        return np.array([0.0], np.float32), {}

    def step(self, action: Any):
        self.applied.append(int(action))
        self.k += 1
        return np.array([float(self.k)], np.float32), 1.0, False, self.k >= self.horizon, {}


def shim(uplink: LinkModel | None = None, downlink: LinkModel | None = None,
         n_actions: int = 3, **kw):
    edge = EdgeModel(uplink or LinkModel(), downlink or LinkModel())
    kw.setdefault("period_ms", P)
    return virtual_clock(CounterEnv(n_actions=n_actions), edge, **kw)


def run(env: gym.Env, actions: list[int]) -> tuple[list[float], list[dict]]:
    obs, info = env.reset(seed=0)
    seen, infos = [float(obs[0])], [info["calf"]]
    for a in actions:
        obs, _, _, _, info = env.step(a)
        seen.append(float(obs[0]))
        infos.append(info["calf"])
    return seen, infos


def test_constant_uplink_delay_of_two_periods() -> None:
    seen, infos = run(shim(uplink=LinkModel(ConstantDelay(2 * P))), [1] * 6)
    assert seen == [0, 0, 0, 1, 2, 3, 4]  # the initial observation is available at once
    assert [i["obs_age_ms"] for i in infos] == [0, P, 2 * P, 2 * P, 2 * P, 2 * P, 2 * P]


def test_action_arrives_after_the_expected_steps() -> None:
    env = shim(downlink=LinkModel(ConstantDelay(2 * P)))
    _, infos = run(env, [1, 2, 1, 2, 1])
    assert env.unwrapped.applied == [0, 0, 1, 2, 1]  # default action until the first arrival
    assert [i["act_age_ms"] for i in infos[1:]] == [None, None, 2 * P, 2 * P, 2 * P]


def test_lost_action_holds_the_last_one() -> None:
    loss = TraceLoss((False, True, True, False), offset=0)
    env = shim(downlink=LinkModel(loss=loss))
    _, infos = run(env, [1, 2, 0, 2, 1])
    assert env.unwrapped.applied == [1, 1, 1, 2, 1]
    assert infos[-1]["act_lost"] == 2


def test_configured_default_action() -> None:
    env = shim(downlink=LinkModel(ConstantDelay(P)), default_action=2)
    run(env, [1, 1])
    assert env.unwrapped.applied == [2, 1]
    with pytest.raises(ValueError, match="default_action"):
        shim(default_action=7)


def test_late_action_is_stale_and_dropped() -> None:
    # a0 sent at 0 arrives at 60; a1 sent at 20 arrives at 20; a3 sent at 60 arrives at 60.
    env = shim(downlink=LinkModel(TraceDelay((60.0, 0.0), offset=0)))
    _, infos = run(env, [1, 2, 0, 1])
    assert env.unwrapped.applied == [0, 2, 2, 1]
    assert infos[-1]["act_stale"] == 1


def test_total_loss_keeps_the_initial_observation() -> None:
    seen, infos = run(shim(uplink=LinkModel(loss=BernoulliLoss(1.0))), [1] * 5)
    assert seen == [0.0] * 6
    assert [i["obs_age_ms"] for i in infos] == [k * P for k in range(6)]
    assert infos[-1]["obs_lost"] == 5


def test_full_queue_drops_are_counted() -> None:
    # 72-bit observations at 720 bit/s take 100 ms each: a one-packet queue overflows.
    slow = LinkModel(bandwidth=Bandwidth(rate_bps=720.0, queue_packets=1))
    seen, infos = run(shim(uplink=slow), [1] * 10)
    assert infos[-1]["obs_dropped"] > 0
    assert infos[-1]["obs_lost"] == 0
    assert seen[5] == 0.0 and seen[6] == 1.0  # first sent at 20 ms, arrives at 120 ms


def test_counts_are_per_episode() -> None:
    env = shim(uplink=LinkModel(loss=BernoulliLoss(1.0)))
    run(env, [1] * 4)
    _, info = env.reset()
    assert info["calf"]["obs_lost"] == 0


def test_baseline_regime_is_transparent() -> None:
    bare = gym.make("CartPole-v1")
    wrapped = virtual_clock(gym.make("CartPole-v1"), regime("baseline"))
    o1, _ = bare.reset(seed=3)
    o2, _ = wrapped.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(200):
        assert np.array_equal(o1, o2)
        a = int(rng.integers(2))
        o1, r1, t1, u1, _ = bare.step(a)
        o2, r2, t2, u2, info = wrapped.step(a)
        assert (r1, t1, u1) == (r2, t2, u2) and info["calf"]["obs_age_ms"] == 0.0
        if t1 or u1:
            o1, _ = bare.reset()
            o2, _ = wrapped.reset()


def rollout(seed: int, steps: int = 300) -> tuple[np.ndarray, list]:
    env = virtual_clock(gym.make("CartPole-v1"), preset("wifi-degraded"), frame_stack=2)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out, infos = [obs], []
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(int(rng.integers(2)))
        out.append(obs)
        infos.append(info["calf"])
        if term or trunc:
            obs, _ = env.reset()
    return np.array(out), infos


def test_same_seed_same_trajectory() -> None:
    a, ia = rollout(7)
    b, ib = rollout(7)
    assert np.array_equal(a, b) and ia == ib
    c, _ = rollout(8)
    assert not np.array_equal(a, c)
    assert sum(i["obs_lost"] for i in ia) > 0  # 10% loss actually happened


def test_frame_stack_action_history_and_age() -> None:
    env = shim(uplink=LinkModel(ConstantDelay(P)), frame_stack=3, action_history=2,
               age_feature=True)
    assert env.observation_space.shape == (3 + 2 * 3 + 1,)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0, 0, 0] + [0] * 6 + [0]
    obs, *_ = env.step(2)
    assert obs.tolist() == [0, 0, 0] + [0, 0, 0] + [0, 0, 1] + [1]
    obs, *_ = env.step(1)
    assert obs.tolist() == [0, 0, 1] + [0, 0, 1] + [0, 1, 0] + [1]
    assert env.observation_space.contains(obs)


def test_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="EdgeModel"):
        virtual_clock(CounterEnv(), "wifi-normal")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="period_ms"):
        shim(period_ms=0.0)
    with pytest.raises(ValueError, match="frame_stack"):
        shim(frame_stack=0, age_feature=True)


def test_sb3_ppo_learns_through_the_shim() -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    kwargs = {"edge": preset("wifi-degraded"), "frame_stack": 3, "action_history": 2}

    def make():
        return make_vec_env("CartPole-v1", n_envs=2, seed=0, vec_env_cls=DummyVecEnv,
                            wrapper_class=virtual_clock, wrapper_kwargs=kwargs)

    venv = make()
    model = without_stray_logs(PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0,
                                   device="cpu"))
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    # Two identically seeded vectorised envs step identically.
    a, b = make(), make()
    oa, ob = a.reset(), b.reset()
    for _ in range(50):
        acts = np.array([1, 0])
        oa, ra, da, _ = a.step(acts)
        ob, rb, db, _ = b.step(acts)
        assert np.array_equal(oa, ob) and np.array_equal(da, db)


@pytest.mark.parametrize("kw", [{}, {"frame_stack": 3, "action_history": 2, "age_feature": True}])
def test_passes_gymnasium_and_sb3_env_checkers(kw: dict) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = virtual_clock(gym.make("CartPole-v1"), preset("wifi-normal"), **kw)
    with pytest.warns(UserWarning):  # CartPole's Box bounds are infinite
        check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


@pytest.mark.parametrize("name", list(CASES))
def test_composed_wrappers_reproduce_the_recorded_shim(name: str) -> None:
    """Observations, rewards, flags, counters and spaces, bit for bit, on fixed seeds."""
    expected = np.load(REFERENCE)
    for key, got in record(virtual_clock, name).items():
        want = expected[key]
        assert got.shape == want.shape, key
        np.testing.assert_array_equal(got, want, err_msg=key)


def test_the_stack_is_one_wrapper_per_concern() -> None:
    env = virtual_clock(CounterEnv(), EdgeModel(), period_ms=P, frame_stack=2,
                        action_history=1, age_feature=True, action_schedule_ms=2 * P)
    layers = []
    while isinstance(env, gym.Wrapper):
        layers.append(type(env))
        env = env.env
    assert layers == [ObservationAge, ScheduledActions, ActionHistory, FrameStack, NetworkDelay]
    assert type(virtual_clock(CounterEnv(), EdgeModel())) is NetworkDelay


def test_frame_stack_receives_every_arrival_of_a_burst() -> None:
    # observations 1 and 2 are held until 60 ms and arrive together, then one a step
    up = LinkModel(TraceDelay((40.0, 20.0, 0.0), offset=0))
    env = FrameStack(NetworkDelay(CounterEnv(), EdgeModel(uplink=up), period_ms=P), 3, flat=True)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0, 0, 0]
    seen = [env.step(1)[0].tolist() for _ in range(3)]
    assert seen == [[0, 0, 0], [0, 0, 0], [1, 2, 3]]


def test_augmentations_also_wrap_a_plain_environment() -> None:
    env = ObservationAge(ActionHistory(FrameStack(CounterEnv(), 2, flat=True), 2), period_ms=P)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0, 0] + [0, 0, 0] * 2 + [0]
    obs, *_ = env.step(2)
    assert obs.tolist() == [0, 1] + [0, 0, 0] + [0, 0, 1] + [0]
    assert env.observation_space.contains(obs)
    with pytest.raises(ValueError, match="needs a NetworkDelay"):
        ScheduledActions(CounterEnv(), 2)
