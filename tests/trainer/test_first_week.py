"""A user's first week (issue 32), each case as the user types it: exit status and the line.

One set of task names (short names and Gymnasium ids wherever a task is named), exact lines
where the old ones misled, `calf train`'s progress ending at its budget, and the LICENSE.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

from tests.trainer.cli_support import call, call_output, one_line

ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "device.command_line"]
PIXEL_IDS = ("CartPole-v1, Pendulum-v1, MiniGrid-Empty-8x8-v0, MiniGrid-DoorKey-8x8-v0, "
             "Walker2d-v5, Hopper-v5")


def _cli(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([*CLI, *argv], capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=timeout)


@pytest.fixture(scope="module")
def nature_run(tmp_path_factory):
    """`pinfactory train --encoder nature-cnn`, named by its Gymnasium id: a plain run."""
    out = tmp_path_factory.mktemp("nature") / "run"
    proc = _cli("train", "--task", "CartPole-v1", "--encoder", "nature-cnn", "--steps", "64",
                "--n-envs", "1", "--no-progress", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0] == f"saved {out}/model.zip"
    return out


@pytest.fixture(scope="module")
def calf_run(tmp_path_factory):
    """`pinfactory calf train` on CartPole for 3000 steps (it runs 3072): (run, stdout,
    stderr)."""
    out = tmp_path_factory.mktemp("calf") / "runs"
    proc = _cli("calf", "train", "--regime", "full", "--env", "CartPole-v1", "--steps", "3000",
                "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out / "seed0", proc.stdout, proc.stderr


# ----------------------------------------------------------------- one set of task names

def test_train_takes_the_gymnasium_id(nature_run):
    assert json.loads((nature_run / "train.json").read_text())["task"] == "cartpole"


@pytest.mark.parametrize("task", ["CartPole-v1", "cartpole-v1", "cartpole"])
def test_train_resolves_a_gymnasium_id_before_checking_it(task, capsys):
    status, err = call(["train", "--task", task, "--algo", "sac"], capsys)
    assert status == 2 and one_line(err) == (
        "pinfactory train: error: sac needs a continuous action space; cartpole's is discrete "
        "(Discrete); use dqn, ppo or a2c")


def test_train_takes_calfs_name_for_the_same_task(capsys):
    status, err = call(["train", "--task", "doorkey", "--algo", "sac"], capsys)
    assert status == 2 and "minigrid-doorkey's is discrete" in one_line(err)


def test_an_unknown_task_names_the_near_ones(capsys):
    status, err = call(["train", "--task", "cartpol"], capsys)
    assert status == 2 and one_line(err) == (
        "pinfactory train: error: task='cartpol' is not a known task; did you mean cartpole? "
        "(known: cartpole, pendulum, minigrid-empty, minigrid-doorkey, walker2d, hopper, or "
        f"their Gymnasium ids: {PIXEL_IDS})")


def test_a_train_config_file_takes_the_gymnasium_id(tmp_path, capsys):
    path = tmp_path / "train.toml"
    path.write_text('task = "MiniGrid-DoorKey-8x8-v0"\nalgo = "ppo"\n')
    status, out, err = call_output(["config", "check", str(path)], capsys)
    assert status == 0 and out == f"{path}: ok (train)\n" and not err


@pytest.mark.parametrize("env", ["minigrid-doorkey", "MiniGrid-DoorKey-8x8-v0", "doorkey"])
def test_calf_takes_every_name_of_doorkey(env, capsys):
    # the environment passes; the budget is the first thing refused
    status, err = call(["calf", "train", "--regime", "full", "--env", env, "--steps", "0",
                        "--out", "x"], capsys)
    assert status == 2 and one_line(err) == ("pinfactory calf train: error: --steps=0 is "
                                             "outside the allowed range [1, 10000000]")


def test_calf_unknown_env_names_the_near_ones(capsys):
    status, err = call(["calf", "train", "--regime", "full", "--env", "doorky", "--out", "x"],
                       capsys)
    assert status == 2 and one_line(err) == (
        "pinfactory calf train: error: --env='doorky' is not a known task; did you mean "
        "doorkey or doorkey-5x5? (known: cartpole, doorkey, doorkey-5x5, or their Gymnasium "
        "ids: CartPole-v1, MiniGrid-DoorKey-8x8-v0, MiniGrid-DoorKey-5x5-v0)")


def test_calf_names_match_its_table():
    from trainer.commands.calf import _ENVS
    from trainer.lab.calf.calf_envs import ENV_SPECS

    assert _ENVS == tuple(ENV_SPECS)


def test_graph_toml_takes_a_short_name(tmp_path, capsys):
    assert call(["graph", "example", "--out", str(tmp_path)], capsys)[0] == 0
    path = tmp_path / "graph.toml"
    path.write_text(path.read_text().replace('id = "CartPole-v1"', 'id = "cartpole"'))
    status, out, err = call_output(["graph", "run", str(path), "--episodes", "1"], capsys)
    assert status == 0, err
    assert out.splitlines()[0] == "episode 0: return 500.00, 500 steps, 0 fallbacks, 0 held steps"


def test_graph_synth_takes_a_short_name(tmp_path, capsys):
    # doorkey is MiniGrid-DoorKey-8x8-v0, which synthesis takes: the teacher is refused next
    teacher = tmp_path / "nope.json"
    status, err = call(["graph", "synth", "--env", "doorkey", "--out", str(tmp_path / "s"),
                        "--teacher", str(teacher)], capsys)
    assert status == 2 and one_line(err) == (f"pinfactory graph synth: error: --teacher="
                                             f"'{teacher}': no such file")


# --------------------------------------------------------------------- lines made exact

def test_serving_a_calf_run_without_handler_calf(calf_run, capsys):
    run, _, _ = calf_run
    status, err = call(["serve", str(run), "--port", "0"], capsys)
    assert status == 2 and one_line(err) == (
        f"pinfactory serve: error: {run}: a CALF run (`pinfactory calf train`), not a "
        "`pinfactory train` run; serve it with --handler calf")


def test_handler_calf_on_a_plain_run(nature_run, tmp_path, capsys):
    status, err = call(["serve", str(nature_run), "--handler", "calf", "--port", "0"], capsys)
    assert status == 2 and one_line(err) == (
        f"pinfactory serve: error: {nature_run}: a `pinfactory train` run, not a CALF run; "
        "serve it with --handler heads (the default)")
    status, err = call(["serve", str(tmp_path), "--handler", "calf", "--port", "0"], capsys)
    assert status == 2 and one_line(err) == (
        f"pinfactory serve: error: {tmp_path}: not a CALF run (needs the config.json and "
        "model.json + model.safetensors of `pinfactory calf train`)")


def test_exporting_a_nature_cnn_run(nature_run, tmp_path, capsys):
    status, err = call(["export", str(nature_run), "--out", str(tmp_path / "b")], capsys)
    assert status == 2 and one_line(err) == (
        f"pinfactory export: error: {nature_run}: encoder nature-cnn cannot be exported to "
        "GLSL; only the MiniConv presets can (miniconv-4 or miniconv-16: `pinfactory train "
        "--encoder miniconv-4`)")


def test_exporting_a_calf_run(calf_run, tmp_path, capsys):
    run, _, _ = calf_run
    status, err = call(["export", str(run), "--out", str(tmp_path / "b")], capsys)
    assert status == 2 and one_line(err) == (
        f"pinfactory export: error: {run}: a CALF run (`pinfactory calf train`) has no pixel "
        "encoder to export; only `pinfactory train` runs of the MiniConv presets (miniconv-4 "
        "or miniconv-16) export to GLSL")


BINARY = bytes([0x7F, 0x45, 0x4C, 0x46, 0x02, 0x01, 0xD0, 0x00, 0xFF])


@pytest.mark.parametrize("argv, what", [
    (["config", "check", "{f}", "--kind", "train"], "a TOML config file (train)"),
    (["graph", "trace", "{f}"], "a JSON-lines call trace (graph run --trace)"),
    (["graph", "run", "{f}"], "a graph TOML config"),
])
def test_a_binary_file_is_one_line_naming_it(argv, what, tmp_path, capsys):
    path = tmp_path / "graph.toml"
    path.write_bytes(BINARY)
    status, err = call([a.format(f=path) for a in argv], capsys)
    prog = " ".join(["pinfactory", *argv[:2]])
    assert status == 2 and one_line(err) == (
        f"{prog}: error: {path}: not a text file (its bytes are not UTF-8: invalid "
        f"continuation byte); expected {what}")


@pytest.mark.parametrize("argv, prog", [
    (["train", "--bogus"], "pinfactory train"),
    (["calf", "train", "--bogus"], "pinfactory calf train"),
    (["graph", "trace", "t.jsonl", "--bogus"], "pinfactory graph trace"),
    (["device", "bench", "b", "--bogus"], "pinfactory device bench"),
    (["--bogus", "train"], "pinfactory"),
])
def test_an_unknown_flag_names_the_subcommand_given_it(argv, prog, capsys):
    status, err = call(argv, capsys)
    assert status == 2 and one_line(err) == (f"{prog}: error: unrecognized arguments: --bogus "
                                             f"(see {prog} --help)")


def test_device_bench_says_what_its_stage_times_add_up_to(tmp_path, capsys):
    import numpy as np

    from shaders.encoder_file import EncoderFile
    from shaders.spec import get_preset
    from shaders.weights import random_weights

    spec = get_preset("miniconv-4")
    EncoderFile(spec, random_weights(spec, np.random.default_rng(0))).save(tmp_path / "run")
    bundle = tmp_path / "bundle"
    assert call(["export", str(tmp_path / "run"), "--profile", "llvmpipe", "--out",
                 str(bundle)], capsys)[0] == 0
    result = tmp_path / "bench.json"
    status, out, err = call_output(["device", "bench", str(bundle), "--frames", "10", "--json",
                                    str(result)], capsys)
    if status == 2 and "EGL" in err:
        pytest.skip(f"no EGL here: {err.strip()}")
    assert status == 0, err
    lines = out.splitlines()
    assert lines[0].endswith("ms a frame, its stages pipelined)")
    assert lines[1] == "  each stage waited for (glFinish), medians of 10 frames:"
    figures = json.loads(result.read_text())
    names = [ln.split()[0] for ln in lines[2:-3]]
    assert names == ["upload", "preprocess", *figures["pass_ms_median"], "readback"]
    assert lines[-3].startswith("  stages one by one") and lines[-3].endswith(
        "ms (the waits add to a pipelined frame's time)")
    stages = [figures["upload_ms_median"], figures["preprocess_ms_median"],
              *figures["pass_ms_median"].values(), figures["readback_ms_median"]]
    # the total is of the same frames and the same waits as the stages (the old figures left
    # upload and preprocess inside the first pass's time): a median of per-frame sums, so no
    # smaller than the smallest stage and finite; its size is a timing, not asserted here
    assert all(s > 0 for s in stages)
    assert max(stages) / len(stages) < figures["stages_ms_median"] < float("inf")


def test_host_stop_returns_once_the_daemon_is_gone(tmp_path, capsys):
    state = tmp_path / "host"
    status, out, err = call_output(["host", "start", "--state-dir", str(state),
                                    "--no-console"], capsys)
    assert status == 0, err
    pid = json.loads(out.splitlines()[0])["pid"]
    status, out, err = call_output(["host", "stop", "--state-dir", str(state)], capsys)
    assert status == 0 and not err
    assert out == f"host daemon {pid} stopped with its services\n"
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_host_stop_from_another_shell_returns_once_the_daemon_is_gone(tmp_path):
    # as a user runs them: the daemon outlives `host start`, init reaps it after it exits
    state = tmp_path / "host"
    start = _cli("host", "start", "--state-dir", str(state), "--no-console", timeout=120)
    assert start.returncode == 0, start.stderr
    pid = json.loads(start.stdout.splitlines()[0])["pid"]
    stop = _cli("host", "stop", "--state-dir", str(state), timeout=120)
    assert stop.returncode == 0 and not stop.stderr
    assert stop.stdout == f"host daemon {pid} stopped with its services\n"
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


# ------------------------------------------------------------ calf train's budget, exact

def test_calf_train_progress_stops_at_the_budget_and_says_what_ran(calf_run):
    _, out, err = calf_run
    # train's rich bar, not a line per step: written to a pipe, its final state on one line
    bars = [ln for ln in out.splitlines() if ln.startswith("cartpole/full/seed0")]
    assert len(bars) == 1, out
    assert re.match(r"cartpole/full/seed0 · return -?\d+\.\d 100% ━+ 3,000/3,000 ", bars[0]), bars
    lines = [ln for ln in err.splitlines() if ln.startswith("  cartpole/full/seed0:")]
    assert lines == ["  cartpole/full/seed0: ran 3072 steps, 72 past --steps 3000: PPO "
                     "collects whole rollouts of 512 steps (64 steps x 8 envs)"], err


# ------------------------------------------------------------------------ licence, docs

def test_the_license_is_the_mit_licence_pyproject_names():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == {"text": "MIT"}
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n\nCopyright (c) 2026 the pinfactory authors\n")
    assert "THE SOFTWARE IS PROVIDED \"AS IS\", WITHOUT WARRANTY OF ANY KIND" in text


def test_webhost_doc_names_the_automation_infobar():
    text = " ".join((ROOT / "docs/webhost.md").read_text().split())
    assert "title bar" not in text
    assert "automation infobar" in text and "--enable-automation" in text
