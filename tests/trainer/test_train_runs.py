"""Runs you can evaluate and resume, through the command line with tiny budgets: `eval`, periodic
evaluation with the best model kept, checkpoints, `--resume`, and Ctrl-C that saves the run."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

from tests.trainer.cli_support import call, call_output, one_line

CLI = [sys.executable, "-m", "device.command_line"]
# one PPO rollout (128 steps) per 128 environment steps: the quickest pixel runs there are
TINY = ["--n-envs", "1", "--no-progress", "--no-tensorboard"]
EVAL_SEED = 1_000_000  # trainer.library.training.EVAL_SEED


def _record(run):
    return json.loads((run / "train.json").read_text())


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """256 steps of pixel CartPole, evaluated (2 episodes) and checkpointed every 128."""
    from device.command_line import main

    out = tmp_path_factory.mktemp("train") / "run"
    status = main(["train", "--steps", "256", *TINY, "--eval-every", "128",
                   "--eval-episodes", "2", "--checkpoint-every", "128", "--out", str(out)])
    assert status == 0
    return out


def test_checkpoints_best_model_and_results_are_saved(run):
    for step in (128, 256):
        d = run / "checkpoints" / f"step_{step}"
        for name in ("model.json", "model.safetensors", "train_state.json",
                     "train_state.safetensors"):
            assert (d / name).is_file(), d / name
        assert json.loads((d / "train_state.json").read_text())["num_timesteps"] == step
    assert not list(run.rglob("*.pkl")) and not (run / "checkpoints" / "step_128" /
                                                 "model.zip").exists()
    best = _record(run / "best")  # a whole run: serve, export and eval take it
    assert (run / "best" / "model.safetensors").is_file()
    assert (run / "best" / "encoder.json").is_file() and best["best_eval"]["step"] in (128, 256)
    record = _record(run)
    assert record["complete"] is True and record["steps_done"] == 256
    assert record["wall_time_s"] > 0 and record["threads"] == 1  # the default
    final = record["final_eval"]
    assert final["episodes"] == 2 and final["seed"] == EVAL_SEED
    assert final["min"] <= final["mean"] <= final["max"] and final["std"] >= 0
    assert record["best_eval"]["mean"] >= final["mean"] and record["best_eval"]["path"] == "best"


def test_eval_prints_mean_std_min_max_on_unseen_seeds(run, tmp_path, capsys):
    gif = tmp_path / "episode.gif"
    status, out, err = call_output(["eval", str(run), "--episodes", "2", "--gif", str(gif)],
                                   capsys)
    assert status == 0, err
    line = one_line(out)
    assert re.search(r"return -?[\d.]+ ± [\d.]+ \(min -?[\d.]+, max -?[\d.]+\) over 2 episodes, "
                     rf"seeds {EVAL_SEED}..{EVAL_SEED + 1} \(deterministic actions, torch; "
                     "random play",
                     line), line
    from PIL import Image

    with Image.open(gif) as im:  # the 84x84 frames the policy got, upscaled 4x
        assert im.size == (336, 336) and im.n_frames >= 2
    status, out, err = call_output(["eval", str(run / "best"), "--episodes", "3", "--json"],
                                   capsys)
    assert status == 0 and "±" in one_line(err)
    summary = json.loads(out)
    assert summary["episodes"] == 3 and len(summary["returns"]) == 3
    assert summary["seed"] == EVAL_SEED and set(summary) >= {"mean", "std", "min", "max"}


def test_eval_through_the_split_loop_plays_the_same_seeded_episodes(run, capsys):
    """GL encoder, bridge, a served head and HID key reports to an emulated host: the seeds'
    episodes as torch plays them, up to the few features GL rounds to the other side."""
    status, out, err = call_output(["eval", str(run), "--episodes", "3", "--split", "--json"],
                                   capsys)
    assert status == 0, err
    line = one_line(err)
    assert f"over 3 episodes, seeds {EVAL_SEED}..{EVAL_SEED + 2}" in line, line
    assert "(deterministic actions, split loop: GL encoder, " in line and " 0 timeouts;" in line
    split = json.loads(out)
    assert split["loop"] == "split" and len(split["returns"]) == 3
    status, out, _ = call_output(["eval", str(run), "--episodes", "3", "--json"], capsys)
    torch_returns = json.loads(out)["returns"]
    assert all(1 <= r <= 500 for r in split["returns"])
    # the same episodes: within a few steps of torch's (GL and torch may differ in a feature's
    # last bit, which can flip a near-tie action)
    assert abs(split["mean"] - sum(torch_returns) / 3) <= 0.25 * max(torch_returns) + 3, \
        (split["returns"], torch_returns)


def test_eval_split_refuses_a_task_without_an_emulated_host(capsys, tmp_path):
    run = tmp_path / "pd"
    run.mkdir()
    (run / "train.json").write_text(json.dumps({"task": "pendulum", "algo": "sac"}))
    status, err = call(["eval", str(run), "--split"], capsys)
    assert status == 2 and one_line(err) == (
        "pinfactory eval: error: --split: pendulum has no emulated host to play it through the "
        "split loop (only cartpole, minigrid-doorkey, minigrid-empty); leave --split out to "
        "evaluate it in torch")


def test_eval_split_plays_minigrid_through_its_framed_window(tmp_path, capsys):
    """MiniGrid's host draws the view at 4x in a window frame; the bundle crops the view back,
    so the split loop's episode is torch's: the same seed, the same return."""
    from device.command_line import main

    out = tmp_path / "mg"
    assert main(["train", "--task", "minigrid-empty", "--steps", "128", *TINY,
                 "--out", str(out)]) == 0
    capsys.readouterr()
    status, out_split, err = call_output(["eval", str(out), "--episodes", "1", "--split",
                                          "--json"], capsys)
    assert status == 0, err
    status, out_torch, _ = call_output(["eval", str(out), "--episodes", "1", "--json"], capsys)
    split, torch_eval = json.loads(out_split), json.loads(out_torch)
    assert split["loop"] == "split" and split["episodes"] == 1
    assert split["returns"] == pytest.approx(torch_eval["returns"], abs=0.05)


def test_train_and_distill_evaluate_on_the_same_seeds():
    from trainer.lab.distillation import state_distill as distill
    from trainer.library import training

    assert training.EVAL_SEED == distill.EVAL_SEED == EVAL_SEED


def test_eval_of_a_missing_run_is_one_line(tmp_path, capsys):
    status, err = call(["eval", str(tmp_path / "nope")], capsys)
    assert status == 2
    assert one_line(err) == f"pinfactory eval: error: {tmp_path / 'nope'}: no such run directory"
    (tmp_path / "empty").mkdir()
    status, err = call(["eval", str(tmp_path / "empty")], capsys)
    assert status == 2 and "no train.json" in one_line(err)


def test_eval_honours_trust_pickle(run, tmp_path, capsys):
    only_zip = tmp_path / "zip"
    shutil.copytree(run, only_zip, ignore=shutil.ignore_patterns("checkpoints", "best"))
    for name in ("model.json", "model.safetensors"):
        (only_zip / name).unlink()
    status, err = call(["eval", str(only_zip), "--episodes", "1"], capsys)
    assert status == 2 and "--trust-pickle" in one_line(err)
    status, err = call(["eval", str(only_zip), "--episodes", "1", "--trust-pickle"], capsys)
    assert status == 0, err


def test_resume_continues_from_the_latest_checkpoint(run, tmp_path, capsys):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    import torch

    before = torch.get_num_threads()
    try:  # a resumed run may change how many threads train it, not what it trains
        status, out, err = call_output(["train", "--resume", str(copy), "--steps", "512",
                                        "--no-tensorboard", "--threads", "2"], capsys)
        assert status == 0, err
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert _record(copy)["threads"] == 2
    assert "resumed at step 256" in out and "trained 512 steps" in out
    record = _record(copy)
    assert record["steps_done"] == 512 and record["steps"] == 512 and record["complete"]
    assert record["wall_time_s"] > _record(run)["wall_time_s"]  # the two segments add up
    assert json.loads((copy / "model.json").read_text())["num_timesteps"] == 512
    assert (copy / "checkpoints" / "step_384").is_dir()  # its checkpoint_every kept: 128
    assert record["eval_every"] == 128 and record["final_eval"]["episodes"] == 2


def test_resume_keeps_the_config_in_one_line(run, capsys):
    status, err = call(["train", "--resume", str(run), "--algo", "a2c", "--steps", "512"],
                       capsys)
    assert status == 2
    assert one_line(err) == (f"pinfactory train: error: --resume {run}: algo = 'a2c' (the "
                             "run's: 'ppo'): a resumed run keeps its config; leave that out, "
                             "or train a new --out")
    status, err = call(["train", "--resume", str(run)], capsys)
    assert status == 2 and "trained for 256 steps already" in one_line(err)
    status, err = call(["train", "--resume", str(run / "nope")], capsys)
    assert status == 2 and "no such run directory" in one_line(err)


def test_ctrl_c_saves_a_resumable_run(tmp_path, capsys):
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([*CLI, "train", "--steps", "1000000", *TINY, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=env)
    assert "training PPO" in proc.stderr.readline()  # training has begun
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(60) == 130
    record = _record(out)
    done = record["steps_done"]
    assert one_line(rest) == (f"pinfactory train: interrupted at step {done} of 1000000; saved "
                              f"the run so far in {out} (pinfactory train --resume {out} "
                              "continues it)")
    assert record["complete"] is False and (out / "model.safetensors").is_file()
    assert (out / "train_state.json").is_file()
    status, err = call(["train", "--out", str(out), "--steps", "256"], capsys)
    assert status == 2 and f"interrupted run ({done} of 1000000 steps); continue it with " \
        f"--resume {out}" in one_line(err)
    status, out_text, err = call_output(["train", "--resume", str(out), "--steps",
                                         str(done + 128)], capsys)
    assert status == 0, err
    record = _record(out)
    assert record["complete"] is True and record["steps_done"] >= done + 128
    assert (f"resumed at step {done}" in out_text) == (done > 0)


def test_eval_plays_on_the_preprocess_the_encoder_was_trained_on(tmp_path):
    """A run whose encoder.json records another preprocess than its train.json (a distilled
    run made before distillation recorded its own) is evaluated on the encoder's."""
    import numpy as np

    from shaders.encoder_file import EncoderFile
    from shaders.spec import PRESETS
    from shaders.weights import random_weights
    from trainer.commands.eval import run_config, run_preprocess
    from trainer.library.pixel_envs import task_preprocess

    run = tmp_path / "run"
    run.mkdir()
    (run / "train.json").write_text(json.dumps({"task": "cartpole", "algo": "ppo",
                                                "filter": "nearest", "crop": False}))
    cfg = run_config(run)
    assert run_preprocess(run, cfg) == task_preprocess("cartpole")  # no encoder.json
    spec = PRESETS["miniconv-4"]
    trained = task_preprocess("cartpole", "area", crop=True)
    EncoderFile(spec, random_weights(spec, np.random.default_rng(0)),
                metadata={"preprocess": trained.to_dict()}).save(run)
    assert run_preprocess(run, cfg) == trained


def test_distillation_records_the_preprocess_its_student_trains_on(tmp_path, monkeypatch):
    from trainer.lab.distillation import state_distill
    from trainer.library.training import TrainConfig

    seen = {}

    def stop(cfg, *args, **kwargs):  # the student's model is built from the config it saves
        seen["cfg"] = cfg
        raise RuntimeError("stop here")

    monkeypatch.setattr(state_distill, "build_model", stop)
    cfg = TrainConfig(task="cartpole", out=str(tmp_path / "d"), filter="nearest", crop=False,
                      progress=False, tensorboard=False)
    dcfg = state_distill.DistillConfig(filter="area", crop=True)
    with pytest.raises(RuntimeError, match="stop here"):
        state_distill.distill(cfg, dcfg, force=False)
    assert (seen["cfg"].filter, seen["cfg"].crop) == ("area", True)
    assert (cfg.filter, cfg.crop) == ("nearest", False)  # the caller's config is left alone
