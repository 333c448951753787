"""Action schedule and plans in the virtual-clock shim: hand-checkable ticks, cover, lateness."""

from __future__ import annotations

import numpy as np
import pytest

from tests.trainer.test_calf_shim import P, shim
from trainer.lab.calf.calf_envs import env_spec, make_env
from trainer.library.net import BernoulliLoss, ConstantDelay, LinkModel, TraceLoss, preset
from trainer.library.net.channel import PlanReceiver

OFFSET = 100  # actions name the observation they were decided on: OFFSET + its tick


def play(env, steps: int, plan: int = 1):
    """Decide on each observation's tick; returns the per-step ``info["calf"]``."""
    obs, info = env.reset(seed=0)
    infos = [info["calf"]]
    for _ in range(steps):
        tick = int(obs[0])
        action = OFFSET + tick if plan == 1 else np.arange(plan) + OFFSET + tick
        obs, _, _, _, info = env.step(action)
        infos.append(info["calf"])
    return infos


def test_each_action_lands_exactly_the_schedule_after_its_observation() -> None:
    env = shim(LinkModel(ConstantDelay(P)), LinkModel(ConstantDelay(P)), n_actions=1000,
               action_schedule_ms=4 * P)
    infos = play(env, 12)
    applied = env.env.applied
    # the starter (the reset observation's only decision) from tick 0, held through tick 4
    assert applied[:5] == [OFFSET] * 5
    assert applied[5:] == [OFFSET + k - 4 for k in range(5, 12)]
    assert infos[5]["act_age_ms"] == 4 * P
    # decided one period after its observation was sent, applied three periods later
    assert all(i["act_age_ms"] == 3 * P for i in infos[6:])
    assert infos[-1]["act_late"] == 0


def test_plans_cover_lost_actions() -> None:
    # the decisions on ticks 4 and 5 (the starter is not sent) are lost on the way down
    lost = TraceLoss((False, False, False, True, True) + (False,) * 20, offset=0)
    down = LinkModel(ConstantDelay(P), lost)
    with_plans = shim(downlink=down, n_actions=1000, action_schedule_ms=2 * P, plan_length=3)
    play(with_plans, 12, plan=3)
    assert with_plans.env.applied[:3] == [OFFSET, OFFSET + 1, OFFSET + 2]  # the starter plan
    assert with_plans.env.applied[3:] == [OFFSET + k - 2 for k in range(3, 12)]
    without = shim(downlink=down, n_actions=1000, action_schedule_ms=2 * P)
    play(without, 12)
    # ticks 6 and 7 lost their actions and held tick 5's
    assert without.env.applied[5:9] == [OFFSET + 3] * 3 + [OFFSET + 6]


def test_actions_after_their_tick_are_late() -> None:
    env = shim(downlink=LinkModel(ConstantDelay(5 * P)), n_actions=1000,
               action_schedule_ms=2 * P)
    infos = play(env, 10)
    # every action but the starter arrives five periods after it was sent, three after its
    # tick: those sent on ticks 1-4 have arrived by tick 9, all late, so the starter holds
    assert infos[-1]["act_late"] == 4
    assert env.env.applied == [OFFSET] * 10


def test_schedule_feature_lists_the_actions_due_before_the_new_one() -> None:
    env = shim(n_actions=3, action_schedule_ms=2 * P, age_feature=True)
    assert env.observation_space.shape == (1 + 2 * 3 + 1,)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0] + [0] * 6 + [0]
    obs, *_ = env.step(2)  # the starter, for tick 0: nothing is planned for ticks 1 and 2
    assert obs.tolist() == [1] + [0] * 6 + [0]
    obs, *_ = env.step(1)  # decided on tick 1, due at tick 3
    assert obs.tolist() == [2] + [0, 0, 0] + [0, 1, 0] + [0]
    obs, *_ = env.step(0)  # decided on tick 2, due at tick 4
    assert obs.tolist() == [3] + [0, 1, 0] + [1, 0, 0] + [0]
    assert env.observation_space.contains(obs)


def test_plan_action_space_and_env_checker() -> None:
    from gymnasium.utils.env_checker import check_env

    env = make_env(env_spec("cartpole"), preset("wifi-degraded"), action_schedule_ms=100,
                   plan_length=4)
    assert env.action_space.shape == (4,)
    with pytest.warns(UserWarning):  # CartPole's Box bounds are infinite
        check_env(env, skip_render_check=True)


def test_same_seed_same_scheduled_run() -> None:
    def rollout() -> list[int]:
        env = make_env(env_spec("cartpole"), preset("wifi-degraded"), action_schedule_ms=100,
                       plan_length=3)
        env.reset(seed=3)
        late = []
        for k in range(200):
            _, _, term, trunc, info = env.step(np.array([k % 2, 1, 0]))
            late.append(info["calf"]["act_late"])
            if term or trunc:
                env.reset()
        return late

    a = rollout()
    assert a == rollout() and max(a) > 0  # Wi-Fi-degraded makes some actions miss their tick


def test_rejects_bad_schedules() -> None:
    with pytest.raises(ValueError, match=r"action_schedule_ms=30.*20.0 ms"):
        shim(action_schedule_ms=30.0)
    with pytest.raises(ValueError, match="action_schedule_ms=-20"):
        shim(action_schedule_ms=-20.0)
    with pytest.raises(ValueError, match=r"plan_length=2 .*\[1, 1\]"):
        shim(plan_length=2)
    with pytest.raises(ValueError, match="plan_length=0"):
        shim(action_schedule_ms=2 * P, plan_length=0)
    env = shim(action_schedule_ms=2 * P, plan_length=3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\) is not a plan of 3 actions"):
        env.step(np.array([1, 2]))


def test_plan_receiver_prefers_the_newest_covering_plan() -> None:
    rx = PlanReceiver(P)
    rx.push(10.0, key=1, first_tick=2, entries=("a0", "a1", "a2"), tag=0.0)
    rx.push(75.0, key=2, first_tick=3, entries=("b0", "b1", "b2"), tag=20.0)
    assert rx.poll(1, 1 * P) is None
    assert rx.poll(2, 2 * P) == ("a0", 0.0)
    assert rx.poll(3, 3 * P) == ("a1", 0.0)  # b has not arrived: it is late for tick 3
    assert rx.poll(4, 4 * P) == ("b1", 20.0)
    assert rx.late == 1
    assert rx.poll(6, 6 * P) is None  # nothing covers tick 6


def test_loss_only_link_with_plans_keeps_every_tick() -> None:
    env = shim(downlink=LinkModel(loss=BernoulliLoss(0.3)), n_actions=1000,
               action_schedule_ms=2 * P, plan_length=6)
    infos = play(env, 200, plan=6)
    assert infos[-1]["act_lost"] > 30
    # six consecutive losses (p = 0.3^6 per tick) did not happen in this seeded run
    assert env.env.applied[3:] == [OFFSET + k - 2 for k in range(3, 200)]
