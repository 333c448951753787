"""`pinfactory webhost train`: a MiniConv pointing student distilled from the DOM teacher."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.trainer.cli_support import call, one_line
from tests.trainer.webhost_support import require_browser_host

CLI = [sys.executable, "-m", "device.command_line"]


def test_a_student_trained_on_the_page_is_a_run_export_takes(tmp_path: Path) -> None:
    require_browser_host()
    run = tmp_path / "run"
    proc = subprocess.run([*CLI, "webhost", "train", "--task", "click-test", "--episodes", "6",
                           "--epochs", "30", "--eval", "2", "--out", str(run)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    # click-test: the teacher clicks once per episode and always wins
    assert summary["labelled_clicks"] == 6 and summary["teacher_success"] == 1.0
    assert summary["last_epoch_mse"] < summary["first_epoch_mse"] / 2
    assert summary["eval_episodes"] == 2 and 0.0 <= summary["student_success"] <= 1.0
    saved = json.loads((run / "train.json").read_text())
    assert saved["student"] == "spatial-softmax" and saved["decisions"] == 1
    assert saved["web_distill"]["labelled_clicks"] == 6
    bundle = tmp_path / "bundle"
    proc = subprocess.run([*CLI, "export", str(run), "--profile", "llvmpipe", "--out",
                           str(bundle)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (bundle / "manifest.json").exists()


def test_a_student_fitted_with_capture_colour_keeps_each_click_s_capture(tmp_path: Path) -> None:
    require_browser_host()
    run = tmp_path / "run"
    proc = subprocess.run([*CLI, "webhost", "train", "--task", "click-test", "--episodes", "4",
                           "--epochs", "20", "--eval", "0", "--augment", "--out", str(run)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["labelled_clicks"] == 4
    # the observations are made again from the captures every epoch, and still fitted
    assert summary["last_epoch_mse"] < summary["first_epoch_mse"]
    saved = json.loads((run / "train.json").read_text())
    assert saved["web_distill"]["config"]["augment"] == "default"


@pytest.mark.parametrize(("options", "message"), [
    (["--size", "8x8"], "size = 8x8: height must be in 16..210, width in 16..160"),
    (["--size", "big"], "size = 'big': expected HxW, e.g. 84x84"),
    (["--lr", "0"], "lr = 0.0: out of range (0, 1]"),
    (["--preset", "miniconv-99"], "miniconv-99"),
    (["--decisions", "21"], "argument --decisions: 21 is outside the allowed range [1, 20]"),
    (["--augment", "shift"], "augment = 'shift': a comma-separated list of gamma, gain, range, "
                             "or 'default'"),
])
def test_bad_settings_are_one_line_before_a_browser_starts(options, message, tmp_path, capsys):
    status, err = call(["webhost", "train", "--out", str(tmp_path / "run"), *options], capsys)
    assert status == 2 and message in one_line(err)
    assert not (tmp_path / "run").exists()


def test_an_earlier_run_is_not_written_over(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.zip").write_bytes(b"earlier")
    status, err = call(["webhost", "train", "--out", str(run)], capsys)
    assert status != 0 and "holds an earlier run; give --force" in one_line(err)
    assert (run / "model.zip").read_bytes() == b"earlier"
