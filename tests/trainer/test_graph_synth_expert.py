"""The privileged-expert teacher of graph synthesis: the planner solves its tasks, DAgger on a
tiny budget yields an SB3 teacher the pipeline's later stages take, bad input is one line.

(The whole pipeline through the CLI is covered by test_graph_synth.py; here the teacher stage
and the two stages that read its model run, which keeps this file to a few seconds.)"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.trainer.cli_support import call_output as call
from tests.trainer.cli_support import one_line
from trainer.lab.synthesis.expert import VIEWS, Expert
from trainer.lab.synthesis.grid_envs import make_env
from trainer.lab.synthesis.pipeline import (
    Run,
    SynthConfig,
    stage_rollouts,
    stage_saliency,
    stage_teacher,
)


def _solve(env_id: str, view: str, seed: int) -> tuple[bool, int]:
    env = make_env(env_id)
    try:
        return Expert(env, view).play(seed)
    finally:
        env.close()


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("env_id", ["MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-UnlockPickup-v0",
                                    "MiniGrid-DoorKey-5x5-v0", "MiniGrid-FourRooms-v0"])
def test_expert_solves_its_tasks(env_id, view):
    for seed in range(3):
        ok, steps = _solve(env_id, view, seed)
        assert ok and steps < 120, (env_id, view, seed, steps)


def test_explore_expert_only_knows_what_it_saw():
    env = make_env("MiniGrid-KeyCorridorS3R3-v0")
    expert = Expert(env, "explore")
    try:
        obs, _ = env.reset(seed=0)
        expert.reset(obs)
        assert 0 < expert.known.sum() < expert.known.size  # rooms behind doors are unseen
        ball = tuple(int(v) for v in env.unwrapped.obj.cur_pos)
        assert not expert.known[ball]  # the target sits behind the locked door
    finally:
        env.close()


def test_dagger_teacher_feeds_the_pipeline(tmp_path):
    # the pipeline's own stages: teacher (DAgger, then PPO), rollouts and saliency read it;
    # single-threaded torch, as synthesise() sets it
    torch.set_num_threads(1)
    cfg = SynthConfig(env="MiniGrid-Empty-5x5-v0", out=str(tmp_path), teacher_from="expert",
                      teacher_steps=600, dagger_iterations=2, expert_ppo_steps=1024,
                      rollout_steps=200).validate()
    run = Run(cfg, tmp_path, log=lambda line: None)
    teacher = stage_teacher(run)
    assert teacher["source"] == "expert (explore) by DAgger" and teacher["ppo_steps"] == 1024
    assert teacher["expert_success_pct"] == 100.0  # iteration 0 is the expert acting
    dagger = json.loads((tmp_path / "dagger.json").read_text())
    assert [h["iteration"] for h in dagger["history"]] == [0, 1]
    assert dagger["history"][1]["dataset"] >= 600
    assert stage_rollouts(run)["steps"] >= 200  # the student, loaded as a PPO teacher, acts
    stage_saliency(run)
    with np.load(tmp_path / "rollouts.npz") as r, np.load(tmp_path / "saliency.npz") as f:
        assert r["teacher_logp"].shape[1] == 7 and f["saliency"].shape == r["obs"].shape


@pytest.mark.parametrize("argv, needle", [
    (["--env", "MiniGrid-LavaGapS5-v0", "--teacher-from", "expert"],
     "--teacher-from=expert: no expert planner for 'MiniGrid-LavaGapS5-v0' (LavaGapEnv)"),
    (["--env", "MiniGrid-Empty-5x5-v0", "--teacher-from", "expert", "--teacher", "t.zip"],
     "--teacher and --teacher-from=expert exclude each other"),
    (["--env", "MiniGrid-Empty-5x5-v0", "--teacher-from", "oracle"],
     "argument --teacher-from: invalid choice: 'oracle'"),
])
def test_bad_expert_input_is_one_line(argv, needle, tmp_path, capsys):
    status, _, err = call(["graph", "synth", *argv, "--out", str(tmp_path / "o")], capsys)
    assert status == 2 and needle in one_line(err), one_line(err)
