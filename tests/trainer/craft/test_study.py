"""The generalisation study: folds and training sets, the interval arithmetic, and a tiny
end-to-end study writing its JSON, figures and policies."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from trainer.commands.craft_study import BUDGET_CHOICES, sizes_list
from trainer.lab.craft.dqn import load_agent
from trainer.lab.craft.interface import ACTION_NVEC, MAX_STEPS, OBSERVATION_SHAPE
from trainer.lab.craft.study import (
    BUDGETS,
    StudyConfig,
    assign_folds,
    episode_lengths,
    family_variant,
    improvement,
    load_variants,
    mean_ci,
    privileged_transitions,
    run_study,
    training_sets,
)

torch.set_num_threads(1)


class HazardEnv(gym.Env):
    """A tiny fixed-interface environment: each step ends the episode with probability
    `hazard`, or one half when the arrow is up (so pressing up shortens episodes)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, hazard: float) -> None:
        self.hazard = hazard
        self.observation_space = gym.spaces.Box(0, 255, OBSERVATION_SHAPE, np.uint8)
        self.action_space = gym.spaces.MultiDiscrete(ACTION_NVEC)
        self.render_mode = "rgb_array"
        self.t = 0

    def _frame(self) -> np.ndarray:
        f = np.zeros(OBSERVATION_SHAPE, np.uint8)
        f[:, : 4 * (self.t % 21)] = 200
        return f

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        return self._frame(), {}

    def step(self, action):
        self.t += 1
        p = 0.5 if int(action[0]) == 1 else self.hazard
        terminated = bool(self.np_random.random() < p)
        return self._frame(), 1.0, terminated, self.t >= MAX_STEPS and not terminated, {}

    def render(self) -> np.ndarray:
        return self._frame()


class NeverUp:
    def act(self, env: gym.Env) -> np.ndarray:
        return np.zeros(3, dtype=np.int64)


class HazardFamily:
    name = "hazard"

    def sample_params(self, rng: np.random.Generator) -> dict[str, Any]:
        return {"hazard": float(rng.uniform(0.05, 0.15))}

    def make_env(self, params: Mapping[str, Any]) -> gym.Env:
        return HazardEnv(params["hazard"])

    def privileged_policy(self, params: Mapping[str, Any]) -> NeverUp:
        return NeverUp()


def test_folds_are_disjoint_and_cover_and_sets_nest() -> None:
    ids = [f"v{i:02d}" for i in range(30)]
    folds = assign_folds(ids, 4, seed=3)
    assert sorted(len(f) for f in folds) == [7, 7, 8, 8]
    flat = [v for f in folds for v in f]
    assert sorted(flat) == ids and len(set(flat)) == 30
    assert folds == assign_folds(ids, 4, seed=3) != assign_folds(ids, 4, seed=4)
    pool = [v for f in folds[1:] for v in f]
    sets = training_sets(pool, [3, 10, 22], seed=0)
    assert set(sets[3]) < set(sets[10]) < set(sets[22]) == set(pool)
    assert not set(sets[22]) & set(folds[0])
    with pytest.raises(ValueError, match="training-set size 23: must be within 1..22"):
        training_sets(pool, [23], seed=0)
    with pytest.raises(ValueError, match="folds = 31"):
        assign_folds(ids, 31, seed=0)


def test_interval_arithmetic_on_known_data() -> None:
    # trained: mean 12, var 4 (n 3); random: mean 6, var 4/3 (n 4); ratio 2.
    imp = improvement([10, 12, 14], [5, 5, 7, 7])
    se = 100 * np.sqrt((4 / 3) / 36 + 144 * (1 / 3) / 6**4)
    assert imp["pct"] == pytest.approx(100.0)
    assert imp["se"] == pytest.approx(se)
    assert (imp["lo"], imp["hi"]) == pytest.approx((100 - 1.959964 * se, 100 + 1.959964 * se))
    ci = mean_ci([1, 2, 3, 4, 5])
    half = 2.776445 * np.sqrt(2.5) / np.sqrt(5)  # t(0.975, 4)
    assert (ci["mean"], ci["lo"], ci["hi"]) == pytest.approx((3, 3 - half, 3 + half), rel=1e-5)
    assert mean_ci([4.0])["lo"] is None


def test_episode_lengths_are_seeded_and_policy_dependent() -> None:
    make = lambda: HazardEnv(0.1)  # noqa: E731
    a = episode_lengths(make, 12, seed=5)
    assert np.array_equal(a, episode_lengths(make, 12, seed=5, batch=5))
    up = episode_lengths(make, 12, seed=5, policy=lambda obs: np.full(len(obs), 4))  # (1,0,0)
    assert up.mean() < a.mean()


def test_tiny_study_end_to_end(tmp_path) -> None:
    fam = HazardFamily()
    rng = np.random.default_rng(0)
    variants = [family_variant(f"hz-{i}", fam, fam.sample_params(rng)) for i in range(4)]
    config = StudyConfig(folds=2, sizes=(1, 2), steps_per_env=8, online_steps=16,
                         pretrain_updates=3, seed_transitions=12, eval_episodes=4,
                         dqn={"first_conv": "one", "features_dim": 16, "hidden": 16,
                              "batch_size": 8, "eps_anneal_steps": 8})
    doc = run_study(variants, config, tmp_path, family="hazard", log=lambda _: None)
    saved = json.loads((tmp_path / "study.json").read_text())
    assert saved["format"] == "pinfactory-craft-study" and saved["version"] == 1
    assert saved == json.loads(json.dumps(doc))
    assert [(r["fold"], r["size"]) for r in doc["runs"]] == [(0, 1), (0, 2), (1, 1), (1, 2)]
    for run in doc["runs"]:
        assert not set(run["train_ids"]) & set(run["test_ids"])
        assert run["seeded"] == 12 * run["size"] and run["online_steps"] == 16
        for row in run["test"]:
            assert row["ci"][0] <= row["improvement_pct"] <= row["ci"][1]
            assert row["episodes"] == 4
        agent = load_agent(tmp_path / "runs" / f"fold{run['fold']}-size{run['size']}" /
                           "policy.json")
        assert agent.env_steps == 16
    # the untrained-network control: once per held-out variant, compared against per row
    assert sorted(doc["control"]) == sorted(v.id for v in variants)
    row = doc["runs"][0]["test"][0]
    assert row["vs_control_ci"][0] <= row["vs_control_pct"] <= row["vs_control_ci"][1]
    assert row["control_mean"] == doc["control"][row["id"]]["mean"]
    assert doc["runs"][0]["vs_control"]["n"] == 2
    assert [b["size"] for b in doc["by_size"]] == [1, 2]
    assert all(b["n"] == 4 for b in doc["by_size"])
    for name in ("split.png", "scaling.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_per_env_budget_grows_each_run_with_its_size(tmp_path) -> None:
    fam = HazardFamily()
    rng = np.random.default_rng(1)
    variants = [family_variant(f"hz-{i}", fam, fam.sample_params(rng)) for i in range(6)]
    config = StudyConfig(folds=2, sizes=(1, 3), steps_per_env=6, budget="per-env",
                         pretrain_updates=0, seed_transitions=0, eval_episodes=2,
                         control=False,
                         dqn={"first_conv": "one", "features_dim": 16, "hidden": 16,
                              "batch_size": 4, "learning_starts": 2, "eps_anneal_steps": 9})
    doc = run_study(variants, config, tmp_path, log=lambda _: None, figures=False)
    assert [(r["size"], r["online_steps"]) for r in doc["runs"]] == [(1, 6), (3, 18)] * 2
    assert doc["config"]["budget"] == "per-env" and doc["config"]["total_online_steps"] == 18
    for run in doc["runs"]:
        agent = load_agent(tmp_path / "runs" / f"fold{run['fold']}-size{run['size']}" /
                           "policy.json")
        # the largest size's epsilon schedule, scaled to the run's share of the steps
        assert agent.config.eps_anneal_steps == {1: 3, 3: 9}[run["size"]]
        assert agent.env_steps == run["online_steps"]
    # the equal budget (the default) gives every size the same steps and the same schedule
    equal = StudyConfig(sizes=(1, 3), steps_per_env=6, dqn={"eps_anneal_steps": 9})
    assert [equal.online_steps_for(s) for s in (1, 3)] == [18, 18]
    assert equal.dqn_for(1)["eps_anneal_steps"] == 9
    with pytest.raises(ValueError, match="budget = 'thesis': must be one of equal, per-env"):
        StudyConfig(budget="thesis").validate()
    with pytest.raises(ValueError, match="online_steps = 100: must be unset with budget"):
        StudyConfig(budget="per-env", online_steps=100).validate()
    assert BUDGET_CHOICES == BUDGETS


def test_study_config_and_cli_errors(tmp_path) -> None:
    with pytest.raises(ValueError, match="sizes: 9 is more than the 6 variants"):
        StudyConfig(folds=3, sizes=(9,)).validate(9)
    with pytest.raises(ValueError, match="pretrain_updates > 0 needs seed_transitions"):
        StudyConfig(seed_transitions=0).validate()
    assert sizes_list("30,10") == (10, 30)
    with pytest.raises(argparse.ArgumentTypeError, match="distinct"):
        sizes_list("10,10")
    from trainer.lab.craft.candidates import write_family_candidates
    from trainer.lab.craft.privileged_rollouts import record_rollouts, save_rollouts

    write_family_candidates("tetris", 3, tmp_path, seed=1)
    first = load_variants(tmp_path)[0]
    recorded = record_rollouts(first.make_env(), first.make_policy(), 30, seed=4)
    save_rollouts(tmp_path / "rollouts" / first.id, recorded, {})
    variants = load_variants(tmp_path)
    assert [v.id for v in variants] == ["tetris-00000", "tetris-00001", "tetris-00002"]
    obs, _ = variants[0].make_env().reset(seed=0)
    assert obs.shape == OBSERVATION_SHAPE and variants[0].family == "tetris"
    # a `craft rollouts` folder seeds the replay (its first transitions) instead of a new one
    assert variants[0].rollouts == tmp_path / "rollouts" / first.id
    assert variants[1].rollouts is None
    seeded = privileged_transitions(variants[0], 20, seed=99)
    np.testing.assert_array_equal(seeded.obs, recorded.obs[:20])
    np.testing.assert_array_equal(seeded.action, recorded.action[:20])
