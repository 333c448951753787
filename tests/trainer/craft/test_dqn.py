"""The pixel DQN's parts: sum-tree sampling, n-step returns, the double-DQN target, action
flattening, learning on a fixed batch and safetensors save/load."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from trainer.lab.craft.dqn import (
    N_ACTIONS,
    DQNAgent,
    DQNConfig,
    double_dqn_target,
    flatten_action,
    flatten_actions,
    load_agent,
    save_agent,
    seed_replay,
    unflatten_action,
)
from trainer.lab.craft.interface import ACTION_NVEC, OBSERVATION_SHAPE
from trainer.lab.craft.replay import NStep, NStepAccumulator, PrioritizedReplay, SumTree

torch.set_num_threads(1)


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, *OBSERVATION_SHAPE), dtype=np.uint8)


def _small_config(**kw) -> DQNConfig:
    return DQNConfig(first_conv="one", features_dim=32, hidden=32, **kw)


def test_sum_tree_samples_in_proportion_to_priority() -> None:
    tree = SumTree(5)
    tree.update(np.arange(5), np.array([1.0, 2.0, 3.0, 4.0, 0.0]))
    assert tree.total == pytest.approx(10.0)
    # Exact prefix intervals: [0,1) -> 0, [1,3) -> 1, [3,6) -> 2, [6,10) -> 3.
    assert tree.find(np.array([0.0, 0.999, 1.0, 2.99, 3.0, 5.99, 6.0, 9.99])).tolist() == \
        [0, 0, 1, 1, 2, 2, 3, 3]
    rng = np.random.default_rng(0)
    draws = np.concatenate([tree.sample(64, rng) for _ in range(500)])
    freq = np.bincount(draws, minlength=5) / draws.size
    np.testing.assert_allclose(freq, [0.1, 0.2, 0.3, 0.4, 0.0], atol=0.01)
    tree.update(np.array([3]), np.array([0.0]))
    assert tree.total == pytest.approx(6.0)
    assert 3 not in tree.sample(256, rng)


def test_n_step_returns_on_a_hand_made_trajectory() -> None:
    obs = [np.full((2,), i, dtype=np.uint8) for i in range(5)]
    acc = NStepAccumulator(3, 0.5)
    out: list[NStep] = []
    rewards = [1.0, 2.0, 3.0, 4.0]
    for t, r in enumerate(rewards):
        out += acc.push(obs[t], t, r, obs[t + 1], terminated=t == 3, truncated=False)
    assert [o.action for o in out] == [0, 1, 2, 3]
    assert [o.ret for o in out] == pytest.approx([1 + 1 + 0.75, 2 + 1.5 + 1, 3 + 2, 4])
    assert [int(o.next_obs[0]) for o in out] == [3, 4, 4, 4]
    assert [o.terminated for o in out] == [False, True, True, True]
    assert [o.discount for o in out] == pytest.approx([0.125, 0.125, 0.25, 0.5])
    # A truncated episode bootstraps from its last observation.
    acc = NStepAccumulator(3, 0.5)
    tail = acc.push(obs[0], 0, 1.0, obs[1], False, False) + \
        acc.push(obs[1], 1, 1.0, obs[2], False, True)
    assert [(o.ret, o.terminated, o.discount) for o in tail] == [(1.5, False, 0.25),
                                                                 (1.0, False, 0.5)]


def test_double_dqn_target_uses_online_argmax_and_target_value() -> None:
    online = torch.tensor([[1.0, 5.0, 2.0], [9.0, 0.0, 1.0]])
    target = torch.tensor([[7.0, 3.0, 8.0], [2.0, 6.0, 4.0]])
    y = double_dqn_target(online, target, torch.tensor([1.0, 1.0]), torch.tensor([0.5, 0.5]),
                          torch.tensor([False, True]))
    # Row 0: online picks action 1, valued by the target at 3 (not its own max 8).
    # Row 1: terminated, no bootstrap.
    assert y.tolist() == pytest.approx([1.0 + 0.5 * 3.0, 1.0])


def test_action_flattening_round_trips() -> None:
    chords = [np.array(c) for c in np.ndindex(*ACTION_NVEC)]
    flat = [flatten_action(c) for c in chords]
    assert sorted(flat) == list(range(N_ACTIONS)) == list(range(20))
    for c, i in zip(chords, flat, strict=True):
        np.testing.assert_array_equal(unflatten_action(i), c)
    np.testing.assert_array_equal(flatten_actions(np.stack(chords)), flat)
    with pytest.raises(ValueError, match="action"):
        flatten_action([5, 0, 0])
    with pytest.raises(ValueError, match="0..19"):
        unflatten_action(20)


def _filled_replay(n: int) -> PrioritizedReplay:
    rng = np.random.default_rng(1)
    frames = _frames(n + 1)
    replay = PrioritizedReplay(n)
    for i in range(n):
        replay.add(NStep(frames[i], int(rng.integers(N_ACTIONS)), float(rng.normal()),
                         frames[i + 1], bool(i % 7 == 6), 0.99 ** 3))
    return replay


def test_updates_reduce_the_td_loss_on_a_fixed_batch() -> None:
    agent = DQNAgent(_small_config(lr=1e-3, batch_size=8, target_sync=10_000))
    replay = _filled_replay(8)
    fixed = replay.sample(8, np.random.default_rng(2), beta=1.0)
    before, _ = agent.td_loss(fixed)
    for _ in range(20):
        agent.update(replay)
    after, td = agent.td_loss(fixed)
    assert after.item() < 0.5 * before.item()
    assert td.shape == (8,)
    # Priorities follow the TD errors: (|td| + eps)^alpha.
    replay.update_priorities(fixed.indices[:1], np.array([2.0]))
    assert replay.tree.get(fixed.indices[:1])[0] == pytest.approx((2.0 + 1e-3) ** 0.6)


def test_seeded_replay_splits_episodes_and_is_kept() -> None:
    frames = _frames(7)
    # Two episodes: 0->1->2 (terminated) and 4->5->6 (cut: 3 is not 2's next frame).
    obs = frames[[0, 1, 4, 5]]
    nxt = frames[[1, 2, 5, 6]]
    t = SimpleNamespace(obs=obs, next_obs=nxt, action=np.array([[1, 0, 0]] * 4),
                        reward=np.array([1, 1, 1, 1], dtype=np.float32),
                        done=np.array([False, True, False, False]))
    replay = PrioritizedReplay(6)
    assert seed_replay(replay, t, n_step=3, gamma=0.5) == 4
    assert replay.ret[:4].tolist() == pytest.approx([1.5, 1.0, 1.5, 1.0])
    assert replay.terminated[:4].tolist() == [True, True, False, False]
    assert replay.seeded[:4].all()
    replay.keep_current()
    for _ in range(5):  # the online ring wraps over slots 4..5 only
        replay.add(NStep(frames[0], 0, 0.0, frames[1], False, 0.97))
    assert replay.seeded[:4].all() and not replay.seeded[4:].any()


def test_save_load_round_trip_without_pickle(tmp_path) -> None:
    agent = DQNAgent(_small_config(seed=3))
    manifest = save_agent(agent, tmp_path / "policy", {"note": "x"})
    doc = json.loads(manifest.read_text())
    assert doc["format"] == "pinfactory-craft-dqn" and doc["meta"] == {"note": "x"}
    weights = tmp_path / "policy.safetensors"
    header = int.from_bytes(weights.read_bytes()[:8], "little")
    assert json.loads(weights.read_bytes()[8:8 + header])  # a safetensors JSON header
    assert not list(tmp_path.glob("*.pt")) and not list(tmp_path.glob("*.pkl"))
    loaded = load_agent(manifest)
    obs = _frames(3, seed=5)
    np.testing.assert_array_equal(loaded.q_values(obs), agent.q_values(obs))
    weights.write_bytes(weights.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(ValueError, match="SHA-256"):
        load_agent(tmp_path / "policy")


def test_config_errors_name_field_and_limit() -> None:
    with pytest.raises(ValueError, match="encoder = 'resnet'"):
        DQNConfig(encoder="resnet").validate()
    with pytest.raises(ValueError, match="gamma = 1.5: must be within"):
        DQNConfig(gamma=1.5).validate()
    with pytest.raises(ValueError, match="unknown field"):
        DQNConfig.from_dict({"lr": 1e-3, "learning_rate": 1e-3})


@pytest.mark.parametrize("encoder", ["miniconv", "nature"])
def test_both_encoders_give_twenty_duelling_q_values(encoder: str) -> None:
    from trainer.lab.craft.dqn import DuellingQNetwork

    net = DuellingQNetwork(encoder, features_dim=16, hidden=16, first_conv="one")
    q = net(torch.from_numpy(_frames(2)))
    assert q.shape == (2, 20)
    # Duelling: the advantages are centred, so the mean Q is the value stream.
    f = net.features(torch.from_numpy(_frames(2)).permute(0, 3, 1, 2).float() / 255.0)
    np.testing.assert_allclose(q.mean(1).detach().numpy(),
                               net.value(f).squeeze(1).detach().numpy(), rtol=1e-4, atol=1e-5)
