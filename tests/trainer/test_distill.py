"""Learning from a privileged teacher: a real SB3 teacher, DAgger into the real split policy,
on a tiny budget; the run files it saves go through `export` and the policy server's loader."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from device.command_line import main
from tests.trainer.cli_support import call, one_line
from trainer.lab.distillation import state_distill as distill_module
from trainer.lab.distillation.state_distill import (
    DistillConfig,
    cartpole_state,
    distill,
    pendulum_state,
    play,
    summary_line,
)
from trainer.library.training import TrainConfig


@pytest.fixture(scope="module")
def distilled(tmp_path_factory):
    out = tmp_path_factory.mktemp("distill") / "run"
    cfg = TrainConfig(task="cartpole", steps=1200, seed=0, out=str(out), n_envs=1,
                      progress=False, tensorboard=True)
    dcfg = DistillConfig(teacher_steps=4000, rounds=3, epochs=16, batch_size=32, n_envs=4,
                         learning_rate=1e-3, eval_episodes=2, finetune_steps=128)
    return cfg, dcfg, distill(cfg, dcfg)


def test_distillation_lowers_its_imitation_loss(distilled):
    _, dcfg, result = distilled
    assert [r.round for r in result.rounds] == [0, 1, 2]
    assert [r.beta for r in result.rounds] == [1.0, 0.5, 0.25]
    assert [r.samples for r in result.rounds] == [400, 800, 1200]
    first, last = result.rounds[0], result.rounds[-1]
    assert first.loss_first == pytest.approx(np.log(2), abs=0.05)  # an untrained student
    assert last.loss < first.loss_first - 0.02
    assert result.teacher_steps <= dcfg.teacher_steps + 4000
    assert all(r.teacher_return >= 9 and r.student_return >= 8 for r in result.rounds)
    # steps/s counts collecting and fitting, not the rounds' evaluation episodes
    assert all(0 < r.train_seconds < r.seconds for r in result.rounds)
    assert result.steps_per_s == pytest.approx(
        1200 / sum(r.train_seconds for r in result.rounds))


def test_distilled_run_is_a_split_policy_that_export_and_serve_take(distilled, tmp_path,
                                                                    capsys):
    from shaders.encoder_file import EncoderFile
    from trainer.library.serve.heads import PolicyHead

    cfg, _, result = distilled
    out = result.out
    for name in ("model.zip", "train.json", "encoder.json", "encoder.safetensors",
                 "head.safetensors", "teacher.json"):
        assert (out / name).is_file(), name
    run = json.loads((out / "train.json").read_text())
    assert run["algo"] == "ppo" and run["distill"]["teacher"] == "state"
    assert len(run["distill"]["rounds"]) == 3
    assert list((out / "tb").rglob("events.out.tfevents.*")), "no TensorBoard scalars"

    head = PolicyHead.load(out)
    saved = EncoderFile.load(out)
    assert saved.metadata["preprocess"]["filter"] == "nearest"
    assert head.preprocess == DistillConfig().preprocess("cartpole")
    feature = np.zeros((2, *saved.spec.output_shape), np.uint8)
    actions = head.act_features(feature)
    assert actions.shape == (2,) and set(actions.tolist()) <= {0, 1}

    assert main(["export", str(out), "--profile", "llvmpipe", "--out",
                 str(tmp_path / "bundle")]) == 0
    assert (tmp_path / "bundle" / "manifest.json").is_file()
    # a distilled run is a run `eval` takes, on its student's own preprocess
    assert main(["eval", str(out), "--episodes", "2", "--json"]) == 0
    line = summary_line(result, cfg, DistillConfig())
    assert "student return" in line and f"{result.steps_per_s:,.0f} steps/s" in line
    assert run["distill"]["steps_per_s"] == pytest.approx(result.steps_per_s)


def test_state_teachers_see_what_the_state_environment_returns():
    for env_id, state in (("CartPole-v1", cartpole_state), ("Pendulum-v1", pendulum_state)):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=3)
        np.testing.assert_allclose(state(env.unwrapped), obs, rtol=1e-6)
        obs, *_ = env.step(env.action_space.sample())
        np.testing.assert_allclose(state(env.unwrapped), obs, rtol=1e-6)


def test_play_runs_each_seeded_episode_once():
    seen = []

    def make():
        env = gym.make("CartPole-v1")
        reset = env.reset

        def seeded(seed=None, **kw):
            seen.append(seed)
            return reset(seed=seed, **kw)

        env.reset = seeded
        return env

    returns = play(make, lambda envs, obs: np.zeros(len(envs), np.int64), 7, seed=10, n_envs=3)
    assert len(returns) == 7 and sorted(seen) == list(range(10, 17))
    assert all(8 <= r <= 12 for r in returns)  # always pushing left: the pole falls in ~10


@pytest.mark.parametrize("argv, expected", [
    (["--task", "hopper"], "task 'hopper' has no state teacher"),
    (["--algo", "dqn"], "--teacher state: algo = 'dqn': the student must be ppo or a2c"),
    (["--teacher", "oracle"], "teacher = 'oracle': must be one of state"),
    (["--dagger-rounds", "0"], "rounds = 0: must be >= 1"),
    (["--augment", "blur"], "augment = 'blur': a comma-separated list of shift, range, gamma"),
    (["--task", "minigrid-empty", "--augment", "drop"],
     "augment = 'drop': drop: minigrid-empty is turn-based; a lost frame changes nothing there"),
])
def test_bad_teacher_input_is_one_line(argv, expected, tmp_path, capsys, monkeypatch):
    # every task has a state teacher today; one without stands in for a task added later
    monkeypatch.delitem(distill_module.STATE_TEACHERS, "hopper")
    args = ["train", "--out", str(tmp_path / "run"), "--no-progress"]
    if "--teacher" not in argv:
        args += ["--teacher", "state"]
    status, err = call(args + argv, capsys)
    assert status == 2
    assert expected in one_line(err)
    assert not (tmp_path / "run").exists()


def test_teacher_options_need_the_teacher(tmp_path, capsys):
    for flag in (["--finetune-steps", "100"], ["--augment"]):
        status, err = call(["train", *flag, "--out", str(tmp_path / "r")], capsys)
        assert status == 2 and "need --teacher state" in one_line(err)


def test_continuous_actions_regress_the_student_mean_onto_a_sac_teacher(tmp_path):
    cfg = TrainConfig(task="pendulum", steps=200, seed=0, out=str(tmp_path / "run"), n_envs=1,
                      progress=False, tensorboard=False)
    dcfg = DistillConfig(teacher_steps=1000, rounds=2, epochs=8, batch_size=32, n_envs=2,
                         eval_episodes=1)
    result = distill(cfg, dcfg)
    assert result.teacher_steps == 1000 and len(result.rounds) == 2
    assert result.rounds[-1].loss < result.rounds[0].loss_first
    assert -2000 < result.student_return <= 0
    assert (tmp_path / "run" / "encoder.json").is_file()


def test_the_student_preprocess_is_checked_before_anything_trains():
    area = DistillConfig(filter="area", crop=True).preprocess("cartpole")
    assert area.filter == "area" and area.crop is not None
    with pytest.raises(ValueError, match="filter"):
        DistillConfig(filter="bicubic").validate(TrainConfig())
    with pytest.raises(ValueError, match="crop"):
        DistillConfig(crop=True).validate(TrainConfig(task="pendulum"))


def test_the_minigrid_state_is_the_fully_observable_grid():
    import minigrid  # noqa: F401
    from minigrid.wrappers import FullyObsWrapper

    from trainer.lab.distillation.grid_teacher import minigrid_state

    env = FullyObsWrapper(gym.make("MiniGrid-DoorKey-5x5-v0"))
    obs, _ = env.reset(seed=1)
    for action in (0, 2, 1, 2):
        state = minigrid_state(env.unwrapped)
        np.testing.assert_array_equal(state[:-2], obs["image"].ravel())
        assert state[-2:].tolist() == [0, 0]  # carries nothing
        obs, *_ = env.step(action)
    key = next(c for c in env.unwrapped.grid.grid if c is not None and c.type == "key")
    env.unwrapped.carrying = key
    assert minigrid_state(env.unwrapped)[-2:].tolist() == [5, 4]  # a yellow key


def test_the_grid_planner_teaches_a_minigrid_student(tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig(task="minigrid-empty", steps=600, seed=0, out=str(out), n_envs=1,
                      progress=False, tensorboard=False)
    dcfg = DistillConfig(rounds=2, epochs=8, batch_size=32, n_envs=2, eval_episodes=2)
    result = distill(cfg, dcfg)
    assert result.teacher_steps == 0 and result.teacher_return > 0.9  # the planner solves it
    assert [r.teacher_return > 0.9 for r in result.rounds] == [True, True]
    assert result.rounds[-1].loss < result.rounds[0].loss_first
    assert json.loads((out / "teacher.json").read_text())["type"] == "minigrid-planner"
    assert (out / "encoder.json").is_file()


def test_a_saved_teacher_is_used_instead_of_training_one(tmp_path, capsys):
    from trainer.lab.distillation.linear_teacher import LinearTeacher

    saved = tmp_path / "teacher.json"
    LinearTeacher(np.array([0.05, 0.2, 1.0, 0.3], np.float32)).save(saved)
    out = tmp_path / "run"
    status = main(["train", "--teacher", "state", "--teacher-file", str(saved), "--steps", "200",
                   "--dagger-rounds", "1", "--n-envs", "1", "--out", str(out), "--no-progress"])
    assert status == 0
    run = json.loads((out / "train.json").read_text())["distill"]
    assert run["teacher_file"] == str(saved) and run["teacher_steps_trained"] == 0
    assert run["teacher_return"] == 500.0  # those gains balance every evaluation episode
    assert LinearTeacher.load(out / "teacher.json").gains.tolist() == pytest.approx(
        [0.05, 0.2, 1.0, 0.3])


def test_a_teacher_file_of_the_wrong_kind_is_one_line(tmp_path, capsys):
    from trainer.lab.distillation.grid_teacher import GridPlannerTeacher
    from trainer.lab.distillation.linear_teacher import LinearTeacher

    planner, short, junk = (tmp_path / n for n in ("planner.json", "short.json", "junk.zip"))
    GridPlannerTeacher().save(planner)
    LinearTeacher(np.ones(3, np.float32)).save(short)
    junk.write_bytes(b"not a zip")
    cases = [
        (["--task", "cartpole"], planner, "not a linear teacher, which is what cartpole takes"),
        (["--task", "cartpole"], short, "3 gains, cartpole's state has 4 values"),
        (["--task", "minigrid-empty"], short, "not a minigrid-planner teacher"),
        (["--task", "pendulum"], junk, "pass --trust-pickle"),  # a pickle is never opened
        (["--task", "pendulum", "--trust-pickle"], junk, "not a Stable-Baselines3 SAC model"),
        (["--task", "cartpole"], tmp_path / "missing.json", "not found"),
    ]
    for argv, path, expected in cases:
        status, err = call(["train", "--teacher", "state", "--teacher-file", str(path),
                            "--out", str(tmp_path / "run"), "--no-progress"] + argv, capsys)
        assert status == 2 and f"teacher_file = '{path}'" in one_line(err), err
        assert expected in one_line(err), err
        assert not (tmp_path / "run").exists()  # nothing written
