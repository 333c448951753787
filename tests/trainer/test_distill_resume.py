"""A --teacher state run evaluates, checkpoints, stops on Ctrl-C and resumes like an RL run:
the MiniGrid planner teaches (no teacher training), written as the user's command lines."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from tests.trainer.cli_support import call, call_output
from trainer.lab.distillation import state_distill

TINY = ["--task", "minigrid-empty", "--teacher", "state", "--n-envs", "1", "--no-progress",
        "--no-tensorboard"]


def _record(out):
    return json.loads((out / "train.json").read_text())


def test_a_distillation_evaluates_and_keeps_checkpoints(tmp_path, capsys):
    out = tmp_path / "run"
    status, stdout, err = call_output(["train", *TINY, "--steps", "600", "--dagger-rounds", "3",
                                       "--eval-every", "400", "--eval-episodes", "2",
                                       "--checkpoint-every", "200", "--out", str(out)], capsys)
    assert status == 0, err
    record = _record(out)
    assert record["complete"] and record["steps_done"] == 600
    # evaluated after the round reaching 400 and at the end, on the unseen seeds
    assert record["final_eval"]["episodes"] == 2 and record["final_eval"]["seed"] == 1_000_000
    assert record["best_eval"]["step"] in (400, 600) and (out / "best" / "model.json").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == \
        ["step_200", "step_400", "step_600"]
    assert (out / "checkpoints" / "step_400" / "model.safetensors").is_file()
    assert not (out / "distill_state").exists()  # complete: nothing to resume
    assert "evaluation: " in stdout and f"checkpoints in {out}/checkpoints" in stdout
    status, err = call(["train", "--resume", str(out)], capsys)
    assert status == 2 and err.strip().splitlines()[-1].endswith(
        f"--resume {out}: no distill_state/ to continue from (a --teacher state run keeps one "
        "when interrupted or with --checkpoint-every; a completed run has none)")


def test_ctrl_c_saves_a_distillation_that_resumes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    student_returns = state_distill.student_returns
    reports = []

    def returns_then_ctrl_c(*args, **kwargs):
        reports.append(args[3])  # the round's evaluation seed: cfg.seed + round
        if len(reports) == 2:  # the user presses Ctrl-C during round 1's report
            os.kill(os.getpid(), signal.SIGINT)
        return student_returns(*args, **kwargs)

    monkeypatch.setattr(state_distill, "student_returns", returns_then_ctrl_c)
    status, stdout, err = call_output(["train", *TINY, "--steps", "2400", "--dagger-rounds",
                                       "4", "--out", str(out)], capsys)
    assert status == 130
    assert err.strip().splitlines()[-1] == (
        f"pinfactory train: interrupted at labelled step 1200 of 2400; saved the run so far in "
        f"{out} (pinfactory train --resume {out} continues it)")
    record = _record(out)
    assert record["complete"] is False and record["steps_done"] == 1200
    assert [r["round"] for r in record["distill"]["rounds"]] == [0, 1]
    state = json.loads((out / "distill_state" / "state.json").read_text())
    assert state["format"] == "pinfactory-distill-state" and state["rounds_done"] == 2
    assert np.load(out / "distill_state" / "obs.npy", allow_pickle=False).shape[0] == 1200
    assert (out / "teacher.json").is_file()  # saved as soon as it existed

    monkeypatch.setattr(state_distill, "student_returns", student_returns)
    for argv, expected in [
        (["--steps", "3000"], "steps = 3000 (the run's: 2400): a resumed distillation keeps "
                              "its labelled steps; leave --steps out"),
        (["--dagger-rounds", "5"], "--dagger-rounds: a resumed distillation keeps its teacher "
                                   "and rounds; leave them out"),
    ]:
        status, err = call(["train", "--resume", str(out), *argv], capsys)
        assert status == 2 and err.strip().splitlines()[-1].endswith(
            f"--resume {out}: {expected}"), err
    status, stdout, err = call_output(["train", "--resume", str(out), "--no-progress"], capsys)
    assert status == 0, err
    assert "resumed at labelled step 1200" in stdout
    record = _record(out)
    assert record["complete"] and record["steps_done"] == 2400
    rounds = record["distill"]["rounds"]
    # rounds 0 and 1 kept, 2 and 3 fitted on top of the restored dataset
    assert [r["round"] for r in rounds] == [0, 1, 2, 3]
    assert [r["samples"] for r in rounds] == [600, 1200, 1800, 2400]
    assert [r["beta"] for r in rounds] == [1.0, 0.5, 0.25, 0.125]
    assert not (out / "distill_state").exists()


@pytest.mark.parametrize("argv, expected", [
    (["--teacher", "state"], "--teacher state, but the run was trained without --teacher"),
])
def test_resuming_an_rl_run_as_a_distillation_is_one_line(argv, expected, tmp_path, capsys):
    out = tmp_path / "rl"
    status = call(["train", "--steps", "128", "--n-envs", "1", "--no-progress",
                   "--no-tensorboard", "--out", str(out)], capsys)[0]
    assert status == 0
    status, err = call(["train", "--resume", str(out), "--steps", "256", *argv], capsys)
    assert status == 2 and expected in err.strip().splitlines()[-1], err
