"""Privileged rollouts: recorded as the thesis's (o, a, r, o', d) tuples of rendered frames,
saved as safetensors with a manifest whose SHA-256 is checked on load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trainer.lab.craft.families import FAMILIES
from trainer.lab.craft.privileged_rollouts import (
    MANIFEST,
    TENSORS,
    RandomPolicy,
    Transitions,
    load_meta,
    load_rollouts,
    record_rollouts,
    save_rollouts,
)

PARAMS = FAMILIES["tetris"].sample_params(np.random.default_rng(4))


@pytest.fixture(scope="module")
def recorded() -> Transitions:
    fam = FAMILIES["tetris"]
    return record_rollouts(fam.make_env(PARAMS), fam.privileged_policy(PARAMS), 300, seed=9)


def test_rollouts_are_the_frames_actions_and_rewards_of_the_episodes(recorded):
    t = recorded
    assert len(t) == 300
    assert t.obs.shape == t.next_obs.shape == (300, 84, 84, 3) and t.obs.dtype == np.uint8
    assert t.action.shape == (300, 3) and t.action.dtype == np.int64
    assert t.reward.dtype == np.float32 and t.done.dtype == bool
    assert (t.action >= 0).all() and (t.action < np.array([5, 2, 2])).all()
    # within an episode each next observation is the following observation
    ends = t.done | t.truncated
    for i in range(299):
        if not ends[i]:
            assert np.array_equal(t.next_obs[i], t.obs[i + 1])
    # replaying the actions from the same seed gives the same frames and rewards
    env = FAMILIES["tetris"].make_env(PARAMS)
    obs, _ = env.reset(seed=9)
    for i in range(300):
        assert np.array_equal(obs, t.obs[i])
        obs, r, term, trunc, _ = env.step(t.action[i])
        assert np.array_equal(obs, t.next_obs[i]) and np.float32(r) == t.reward[i]
        assert term == t.done[i]
        if term or trunc:
            obs, _ = env.reset()
    # the same call again records the same transitions
    again = record_rollouts(FAMILIES["tetris"].make_env(PARAMS),
                            FAMILIES["tetris"].privileged_policy(PARAMS), 300, seed=9)
    assert np.array_equal(again.obs, t.obs) and np.array_equal(again.action, t.action)


def test_a_rollout_file_round_trips_and_stores_each_frame_once(recorded, tmp_path):
    meta = {"family": "tetris", "params": PARAMS, "seed": 9}
    out = save_rollouts(tmp_path / "r", recorded, meta)
    back = load_rollouts(out)
    for name in ("obs", "action", "reward", "next_obs", "done", "truncated"):
        a, b = getattr(recorded, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert load_meta(out) == meta
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["transitions"] == 300
    assert manifest["frames"] < 2 * 300 * 0.6  # next frames are shared, not stored twice
    with pytest.raises(FileExistsError, match="already holds a rollout file"):
        save_rollouts(out, recorded, meta)


def test_a_changed_tensor_file_is_refused_by_its_hash(recorded, tmp_path):
    out = save_rollouts(tmp_path / "r", recorded, {})
    data = bytearray((out / TENSORS).read_bytes())
    data[-1] ^= 0xFF  # one bit of the last frame
    (out / TENSORS).write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"SHA-256 .* does not match the manifest's"):
        load_rollouts(out)


def test_a_manifest_of_another_format_is_refused(tmp_path):
    (tmp_path / MANIFEST).write_text(json.dumps({"format": "something-else", "version": 1}))
    with pytest.raises(ValueError, match="not a rollout manifest"):
        load_rollouts(tmp_path)


def test_bad_requests_and_bad_policies_are_refused():
    fam = FAMILIES["catcher"]
    env = fam.make_env(fam.sample_params(np.random.default_rng(0)))
    with pytest.raises(ValueError, match=r"transitions = 0: expected an integer 1\.\."):
        record_rollouts(env, RandomPolicy(0), 0, seed=1)

    class Wild:
        def act(self, env):
            return np.array([7, 0, 0])

    with pytest.raises(ValueError, match="arrow = 7: out of range 0..4"):
        record_rollouts(env, Wild(), 5, seed=1)
    with pytest.raises(ValueError, match=r"Transitions.reward: .* expected shape \(2,\)"):
        Transitions(np.zeros((2, 84, 84, 3), np.uint8), np.zeros((2, 3), np.int64),
                    np.zeros(2, np.float64), np.zeros((2, 84, 84, 3), np.uint8),
                    np.zeros(2, bool))
