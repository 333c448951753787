"""`pinfactory config check|docs`, and the train / calf train configs checked by their schema."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from device.command_line import build_parser, main
from device.schema import load_with_args
from trainer.commands.calf import TRAIN_SCHEMA as CALF_TRAIN_SCHEMA
from trainer.commands.config import KINDS, check, kind_of, reference

ROOT = Path(__file__).resolve().parents[2]


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_committed_reference_is_the_generated_one():
    committed = (ROOT / "docs/config.md").read_text()
    assert committed == reference(), "regenerate: pinfactory config docs > docs/config.md"
    for table in ("[server]", "[control]", "[gadget]", "[[can.frames]]", "[units.NAME]",
                  "[wifi]", "## train", "## calf-train"):
        assert table in committed


def test_config_docs_prints_the_reference(capsys):
    assert main(["config", "docs"]) == 0
    assert capsys.readouterr().out == reference()


@pytest.mark.parametrize("name, kind", [
    ("device.toml", "device"), ("device.example.toml", "device"), ("graph.toml", "graph"),
    ("cartpole.graph.toml", "graph"), ("pinfactory-firstboot.toml", "firstboot"),
    ("train.toml", "train"), ("calf-full.toml", "calf-train"), ("gadget.toml", "gadget"),
])
def test_the_kind_comes_from_the_file_name(name, kind):
    assert kind_of(name).name == kind


def test_config_check_good_and_bad_files_through_the_cli(tmp_path, capsys):
    good = write(tmp_path, "device.toml", '[server]\nport = 7601\n[gadget]\nserial = "7"\n')
    assert main(["config", "check", str(good)]) == 0
    assert capsys.readouterr().out == f"{good}: ok (device)\n"
    assert main(["config", "check", str(good), "--kind", "gadget"]) == 0
    assert capsys.readouterr().out == f"{good}: ok (gadget)\n"
    bad = write(tmp_path, "device.toml", "[contrl]\ndecisions = 3\n")
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"pinfactory config check: error: {bad}: [contrl]: unknown table; known: "
                   "server, encoder, capture, control, actuator, gadget, can")
    other = write(tmp_path, "settings.toml", "x = 1\n")
    assert main(["config", "check", str(other)]) == 2
    assert "give --kind (one of gadget, can, device" in capsys.readouterr().err
    assert main(["config", "check", str(tmp_path / "missing.toml"), "--kind", "graph"]) == 2
    assert "missing.toml: config file not found" in capsys.readouterr().err


def test_config_check_in_a_real_process_exits_2_with_one_line(tmp_path):
    bad = write(tmp_path, "graph.toml", '[graph]\nroot = "m"\n[units.m]\nentry = "a.b:c"\n'
                                        "kmax = 25\n")
    out = subprocess.run([sys.executable, "-m", "device.command_line", "config", "check", str(bad)],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.splitlines() == [
        f"pinfactory config check: error: {bad}: [units.m] kmax: unknown key; known: kind, "
        "edges, k_min, k_max, placement, deadline_ms, fallback, entry, params, path, algo, "
        "weights, deterministic, termination"]


def test_every_kind_checks_its_example(tmp_path):
    firmware = ROOT / "firmware"
    assert check(firmware / "device.example.toml") == "device"
    assert check(firmware / "device.example.toml", "gadget") == "gadget"
    assert check(firmware / "pinfactory-firstboot.example.toml") == "firstboot"
    assert {k.name for k in KINDS} >= {"device", "gadget", "can", "firstboot", "graph", "train",
                                       "calf-train"}
    assert check(write(tmp_path, "calf.toml", 'regime = "full"\nsteps = 10\n')) == "calf-train"


@pytest.mark.parametrize("text, message", [
    ('steps = "100"', r"train\.toml: steps = '100': expected an integer >= 1$"),
    ("steps = 0", r"train\.toml: steps = 0: expected an integer >= 1$"),
    ('algo = "rainbow"', r"algo = 'rainbow': expected one of 'ppo', 'a2c', 'dqn'"),
    ("stesp = 100", r"train\.toml: stesp: unknown key; known: algo, task, encoder, steps"),
    ("progress = 1", r"progress = 1: expected true or false$"),
])
def test_a_bad_train_toml_is_one_line_and_status_2(tmp_path, capsys, text, message):
    path = write(tmp_path, "train.toml", text + "\n")
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert re.search(message, err.strip())
    assert not (tmp_path / "run").exists()


def test_train_flags_override_the_file(tmp_path):
    from trainer.commands.train_config import TRAIN_SCHEMA, config_from
    from trainer.library.training import TrainConfig

    path = write(tmp_path, "train.toml", 'algo = "a2c"\nsteps = 100\nlearning_rate = 1\n')
    args = build_parser().parse_args(["train", "--config", str(path), "--steps", "7"])
    cfg = config_from(TrainConfig, args)
    assert (cfg.algo, cfg.steps, cfg.learning_rate) == ("a2c", 7, 1.0)
    assert cfg.n_envs == TRAIN_SCHEMA.table.key("n_envs").default == TrainConfig().n_envs


def test_calf_train_config_file_with_flags_over_it(tmp_path):
    path = write(tmp_path, "calf.toml", 'regime = "full"\nout = "runs/x"\nseeds = [1, 2]\n'
                                        'steps = 5000\nset = ["n_steps=64"]\n')
    args = build_parser().parse_args(["calf", "train", "--config", str(path), "--steps", "10"])
    values = load_with_args(CALF_TRAIN_SCHEMA.table, args.config, args)
    assert values["regime"] == "full" and values["seeds"] == [1, 2]
    assert values["steps"] == 10 and values["set"] == ["n_steps=64"]
    assert values["env"] == "cartpole" and values["quiet"] is False  # schema defaults
    args = build_parser().parse_args(["calf", "train", "--regime", "baseline", "--out", "o"])
    assert load_with_args(CALF_TRAIN_SCHEMA.table, None, args)["steps"] == 150_000


@pytest.mark.parametrize("text, argv, message", [
    ('regime = "full"\nout = "o"\nsteps = "100"\n', [],
     r"calf\.toml: steps = '100': expected an integer$"),
    ('regime = "fast"\nout = "o"\n', [], r"--regime='fast' is not one of baseline, delay-only"),
    ('regime = "full"\nout = "o"\nsteps = 0\n', ["--seeds", "2"],
     r"--steps=0 is outside the allowed range \[1, 10000000\]"),
    ('out = "o"\n', [], r"--regime is required \(or regime = \.\.\. in --config FILE\)$"),
    ('regime = "full"\nout = "o"\nseeds = [1, 1]\n', [], r"--seeds=\[1, 1\] repeats a seed"),
    ('regime = "full"\nout = "o"\nsetp = 3\n', [], r"calf\.toml: setp: unknown key; known: "),
    ('regime = "full"\n', ["--steps", "0"], r"--out is required"),
])
def test_a_bad_calf_train_config_stops_before_training(tmp_path, capsys, text, argv, message):
    path = write(tmp_path, "calf.toml", text.replace('out = "o"', f'out = "{tmp_path}/o"'))
    assert main(["calf", "train", "--config", str(path), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists()
    assert re.search(message, err), err
