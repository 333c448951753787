"""The procedural families: the fixed interface, determinism under a seed, reproducible and
varied parameters, clear refusals of bad parameters, and privileged agents that beat random
play without touching the state they read."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from trainer.lab.craft.families import FAMILIES, get_family
from trainer.lab.craft.families.base import check_action
from trainer.lab.craft.families.tetris import WEIGHTS, board_features, placement_scores
from trainer.lab.craft.interface import (
    ACTION_NVEC,
    MAX_STEPS,
    OBSERVATION_SHAPE,
    Family,
    PrivilegedPolicy,
)
from trainer.lab.craft.privileged_rollouts import RandomPolicy

NAMES = sorted(FAMILIES)

# Small variants the agents are compared on: quick to play, with room to do well.
SMALL = {
    "tetris": {"width": 8, "height": 14, "pieces": list("IOTSZJL"), "randomizer": "bag",
               "preview": 2, "hold": False, "gravity_interval": 2, "gravity_min": 2,
               "speedup_every": 0, "lines_goal": 0, "topout_rows": 0,
               "line_rewards": [0.0, 1.0, 3.0, 5.0, 8.0], "piece_reward": 0.0,
               "survival_reward": 0.0, "game_over_reward": -1.0, "background": [10, 10, 30]},
    "catcher": {"cols": 10, "rows": 10, "paddle_width": 2, "spawn_prob": 0.3,
                "bad_fraction": 0.3, "fall_interval": 1, "lives": 3, "dash": 2,
                "shield_steps": 3, "shield_cooldown": 10, "miss_costs_life": True,
                "catch_goal": 0, "catch_reward": 1.0, "bad_penalty": 1.0, "miss_penalty": 0.5,
                "survival_reward": 0.0,
                "colours": {"background": [0, 0, 0], "good": [0, 255, 0], "bad": [255, 0, 0],
                            "paddle": [200, 200, 200], "shield": [0, 0, 255],
                            "lives": [255, 255, 0]}},
    "maze": {"size": 9, "loops": 0.2, "coins": 6, "enemies": 1, "enemy_interval": 2,
             "enemy_chase": 0.3, "lives": 2, "dash": 2, "freezes": 1, "freeze_steps": 10,
             "coin_reward": 1.0, "clear_bonus": 2.0, "hit_penalty": 1.0, "step_penalty": 0.01,
             "colours": {"wall": [90, 90, 90], "floor": [0, 0, 0], "player": [255, 255, 255],
                         "coin": [255, 220, 0], "enemy": [255, 0, 0], "frozen": [0, 120, 255]}},
}


def _play(env, policy, seed: int) -> tuple[int, float, list[np.ndarray]]:
    obs, _ = env.reset(seed=seed)
    frames, total = [obs], 0.0
    while True:
        obs, reward, terminated, truncated, _ = env.step(policy.act(env))
        frames.append(obs)
        total += reward
        if terminated or truncated:
            return env.unwrapped.steps, total, frames


@pytest.mark.parametrize("name", NAMES)
def test_each_family_meets_the_interface(name):
    fam = FAMILIES[name]
    assert isinstance(fam, Family) and fam.name == name and get_family(name) is fam
    params = fam.sample_params(np.random.default_rng(7))
    json.dumps(params)  # JSON-serialisable
    env = fam.make_env(params)
    assert env.observation_space.shape == OBSERVATION_SHAPE
    assert env.observation_space.dtype == np.uint8
    assert tuple(env.action_space.nvec) == ACTION_NVEC
    assert env.render_mode == "rgb_array"
    obs, info = env.reset(seed=3)
    assert obs.shape == OBSERVATION_SHAPE and obs.dtype == np.uint8
    assert env.observation_space.contains(obs) and isinstance(info, dict)
    assert np.array_equal(env.render(), obs)
    policy = RandomPolicy(1)
    seen = {obs.tobytes()}
    for _ in range(60):
        a = policy.act(env)
        assert env.action_space.contains(a)
        obs, reward, terminated, truncated, info = env.step(a)
        assert obs.shape == OBSERVATION_SHAPE and obs.dtype == np.uint8
        assert isinstance(reward, float) and np.isfinite(reward)
        assert np.array_equal(env.render(), obs)
        seen.add(obs.tobytes())
        if terminated or truncated:
            env.reset()
    assert len(seen) > 5  # the frames change with play
    # wrong actions are refused, naming the field and the range
    for bad, match in (([5, 0, 0], r"arrow = 5: out of range 0..4"),
                       ([0, 2, 0], r"button_a = 2"), ([0, 0], r"shape \(2,\)"),
                       (np.array([0.5, 0, 0]), "not integer")):
        with pytest.raises(ValueError, match=match):
            env.step(np.asarray(bad))


@pytest.mark.parametrize("name", NAMES)
def test_the_same_seed_and_actions_give_the_same_episode_byte_for_byte(name):
    fam = FAMILIES[name]
    params = fam.sample_params(np.random.default_rng(11))
    runs = []
    for _ in range(2):
        env = fam.make_env(params)
        obs, _ = env.reset(seed=0)  # seed 0 too (the Tetris engine alone would not seed it)
        policy, out = RandomPolicy(5), [obs.tobytes()]
        for _ in range(150):
            obs, r, term, trunc, _ = env.step(policy.act(env))
            out.append(obs.tobytes() + np.float64(r).tobytes() + bytes([term, trunc]))
            if term or trunc:
                obs, _ = env.reset()
                out.append(obs.tobytes())
        runs.append(out)
    assert runs[0] == runs[1]
    # another seed, the same actions: another episode
    trajectories = []
    for seed in (0, 1):
        env = fam.make_env(params)
        env.reset(seed=seed)
        policy = RandomPolicy(5)
        trajectories.append([env.step(policy.act(env))[0].tobytes() for _ in range(30)])
    assert trajectories[0] != trajectories[1]


@pytest.mark.parametrize("name", NAMES)
def test_parameters_are_reproducible_varied_and_checked(name):
    fam = FAMILIES[name]
    draws = [fam.sample_params(np.random.default_rng(s)) for s in range(30)]
    again = [fam.sample_params(np.random.default_rng(s)) for s in range(30)]
    assert draws == again
    assert len({json.dumps(d, sort_keys=True) for d in draws}) == 30
    for key in draws[0]:
        assert len({json.dumps(d[key]) for d in draws}) > 1, f"{key} never varies"
    for d in draws[:10]:
        fam.make_env(d)  # every sampled variant builds
    good = draws[0]
    with pytest.raises(ValueError, match=rf"^{name} parameter 'nonsense' is unknown"):
        fam.make_env({**good, "nonsense": 1})
    missing = dict(good)
    key = sorted(missing)[0]
    del missing[key]
    with pytest.raises(ValueError, match=rf"^{name} parameter {key} is missing"):
        fam.make_env(missing)


@pytest.mark.parametrize(("name", "key", "value", "match"), [
    ("tetris", "width", 40, r"^tetris parameter width = 40: out of range 6..12$"),
    ("tetris", "pieces", ["I", "Q"], r"'Q' is not a piece"),
    ("tetris", "gravity_min", 5, r"gravity_min = 5: out of range 1..2"),
    ("catcher", "paddle_width", 5.5, r"paddle_width = 5.5: expected an integer 1..5"),
    ("catcher", "spawn_prob", 2.0, r"spawn_prob = 2.0: out of range 0.05..0.6"),
    ("maze", "size", 10, r"size = 10: must be odd"),
    ("maze", "coins", 30, r"coins = 30: .* exceeds the 16 rooms"),
])
def test_a_bad_parameter_is_named_with_its_value_and_limit(name, key, value, match):
    with pytest.raises(ValueError, match=match):
        FAMILIES[name].make_env({**SMALL[name], key: value})


@pytest.mark.parametrize("name", NAMES)
def test_episodes_end_within_the_step_cap(name):
    fam = FAMILIES[name]
    params = dict(SMALL[name])
    if name == "catcher":
        params.update(spawn_prob=0.05, bad_fraction=0.0, lives=5, miss_costs_life=False)
    env = fam.make_env(params)

    class Idle:
        def act(self, env):
            return np.zeros(3, dtype=np.int64)

    steps, _, _ = _play(env, Idle(), seed=2)
    assert steps <= MAX_STEPS


def _state(env) -> bytes:
    """Everything of the environment's state the privileged agents read, as bytes."""
    e = env.unwrapped
    if hasattr(e, "game"):
        g = e.game
        held = [t.matrix.tobytes() for t in g.holder.get_tetrominoes()]
        parts = [g.board.tobytes(), g.active_tetromino.matrix.tobytes(), repr(
            (g.x, g.y, g.has_swapped, list(g.queue.get_queue()), held, e.piece_serial,
             e.steps, g.randomizer.rng.bit_generator.state)).encode()]
    else:
        d = {k: v for k, v in vars(e).items() if k not in ("canvas", "_np_random", "np_random")}
        parts = [repr(sorted((k, v.tobytes() if isinstance(v, np.ndarray) else v)
                             for k, v in d.items() if k != "_frame")).encode()]
    parts.append(repr(e.np_random.bit_generator.state).encode())
    return b"".join(parts)


@pytest.mark.parametrize("name", NAMES)
def test_the_privileged_agent_beats_random_and_leaves_the_state_alone(name):
    fam = FAMILIES[name]
    params = SMALL[name]
    env = fam.make_env(params)
    policy = fam.privileged_policy(params)
    assert isinstance(policy, PrivilegedPolicy)
    # read-only: acting never changes the state, over a whole stretch of play
    env.reset(seed=0)
    for _ in range(80):
        before = _state(env)
        a = policy.act(env)
        assert _state(env) == before
        check_action(a)
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    seeds = (0, 1, 2)
    priv = [_play(fam.make_env(params), fam.privileged_policy(params), s)[:2] for s in seeds]
    rand = [_play(fam.make_env(params), RandomPolicy(s), s)[:2] for s in seeds]
    priv_len, priv_ret = np.mean([p[0] for p in priv]), np.mean([p[1] for p in priv])
    rand_len, rand_ret = np.mean([r[0] for r in rand]), np.mean([r[1] for r in rand])
    assert priv_ret > rand_ret + 1.0, (priv, rand)
    if name == "tetris":  # longer is better in Tetris
        assert priv_len > 3 * rand_len, (priv, rand)


def test_the_placement_scores_match_the_boards_they_stand_for():
    rng = np.random.default_rng(3)
    weights = np.asarray(WEIGHTS)
    shapes = [np.array(m, np.uint8) for m in (
        [[0, 0, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0], [0, 0, 0, 0]],
        [[0, 1, 0], [1, 1, 1], [0, 0, 0]], [[1, 0, 1], [1, 1, 1], [0, 0, 0]], [[1, 1], [1, 1]])]
    for _ in range(60):
        h, w = 12, 8
        occ = np.zeros((h, w), bool)
        for c in range(w):
            k = int(rng.integers(0, 6))
            occ[h - k:, c] = rng.random(k) < 0.8
        for r in range(h):
            if occ[r].all():
                occ[r, rng.integers(w)] = False
        m = np.rot90(shapes[rng.integers(len(shapes))], int(rng.integers(4)))
        cols = np.arange(-3, w)
        scores = placement_scores(occ, m, cols, weights)
        for c, s in zip(cols, scores, strict=True):
            ys, xs = np.nonzero(m)
            xs = xs + c
            if xs.min() < 0 or xs.max() >= w:
                assert s == -np.inf
                continue
            d = -ys.min()
            while (ys + d + 1).max() < h and not occ[ys + d + 1, xs].any():
                d += 1
            board = occ.copy()
            board[ys + d, xs] = True
            assert s == pytest.approx(weights @ np.array(board_features(board)))


def test_make_env_does_not_keep_the_callers_parameters():
    fam = FAMILIES["tetris"]
    params = copy.deepcopy(SMALL["tetris"])
    env = fam.make_env(params)
    params["pieces"].append("mono")
    assert env.unwrapped.p["pieces"] == list("IOTSZJL")
