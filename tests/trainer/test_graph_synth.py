"""Saliency-guided graph synthesis end to end on a tiny budget (MiniGrid-Empty-5x5), through the
real CLI: every stage's artefact, resume, the written graph in the engine, traces, bad input."""

from __future__ import annotations

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest

from device.command_line import main
from tests.trainer.cli_support import call_output as call
from tests.trainer.cli_support import one_line
from trainer.lab.synthesis.pipeline import ARTEFACTS, STAGES, SynthConfig
from trainer.lab.synthesis.regimes import majority_filter, merge_short, smooth
from trainer.lab.synthesis.rollouts import returns_to_go
from trainer.lab.synthesis.unit_pretraining import call_labels

ENV = "MiniGrid-Empty-5x5-v0"
TINY = ["--env", ENV, "--steps", "1024", "--rollout-steps", "400", "--finetune-steps", "256",
        "--distill-updates", "30", "--mask-episodes", "1", "--eval-episodes", "2"]




@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "run"
    status = main(["graph", "synth", *TINY, "--out", str(out), "--k", "2", "--horizon", "4"])
    assert status == 0
    return out


def test_every_stage_writes_its_artefacts(run_dir):
    for stage in STAGES:
        for name in ARTEFACTS[stage]:
            assert (run_dir / name).is_file(), f"{stage}: {name} missing"
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert set(manifest["stages"]) == set(STAGES)
    assert all(rec["seconds"] >= 0 for rec in manifest["stages"].values())
    reg = json.loads((run_dir / "regimes.json").read_text())
    assert reg["k"] == 2 and sum(r["frames"] for r in reg["regimes"]) > 0
    assert reg["pca"]["explained"] >= 0.95 - 1e-9
    with np.load(run_dir / "saliency.npz") as f, np.load(run_dir / "rollouts.npz") as r:
        sal, obs = f["saliency"], r["obs"]
    assert sal.shape == obs.shape and np.isclose(sal.reshape(len(sal), -1).max(1), 1).any()
    masking = json.loads((run_dir / "masking.json").read_text())
    assert {"none", "top", "random"} <= set(masking)
    ev = json.loads((run_dir / "eval.json").read_text())
    assert ev["episodes"] == 2 and 0.0 <= ev["success_pct"] <= 100.0
    for png in ("saliency_maps.png", "pca.png", "labels.png", "timeline.png"):
        assert (run_dir / png).read_bytes()[:4] == b"\x89PNG"


def test_resume_skips_finished_stages(run_dir, capsys):
    before = (run_dir / "router.safetensors").stat().st_mtime_ns
    status, out, _ = call(["graph", "synth", *TINY, "--out", str(run_dir), "--k", "2",
                           "--horizon", "4"], capsys)
    assert status == 0
    assert out.count("artefacts present, skipped") == len(STAGES)
    assert (run_dir / "router.safetensors").stat().st_mtime_ns == before
    (run_dir / "eval.json").unlink()
    status, out, _ = call(["graph", "synth", *TINY, "--out", str(run_dir), "--k", "2",
                           "--horizon", "4"], capsys)
    assert status == 0 and "[9/10] evaluate:" in out and "[7/10] finetune: artefacts" in out


def test_written_graph_runs_in_the_engine_and_traces(run_dir, tmp_path, capsys):
    # a copy elsewhere: every file graph.toml names is relative to it
    moved = tmp_path / "moved"
    shutil.copytree(run_dir, moved, ignore=shutil.ignore_patterns("teacher*", "rollouts*"))
    trace = tmp_path / "trace.jsonl"
    status, out, err = call(["graph", "run", str(moved / "graph.toml"), "--episodes", "2",
                             "--trace", str(trace)], capsys)
    assert status == 0, err
    assert out.count("episode ") >= 2
    events = [json.loads(line) for line in trace.read_text().splitlines()]
    calls = [e for e in events if e["event"] == "call"]
    assert calls and all(e["to"] in ("expert0", "expert1") for e in calls)
    # commitment: every specialist call ends by the forced return at k_max = H = 4
    assert all(e["k"] == 4 for e in events if e["event"] == "forced_return")
    png = tmp_path / "timeline.png"
    status, _, err = call(["graph", "trace", str(trace), "--png", str(png)], capsys)
    assert status == 0 and png.is_file(), err


def test_specialists_on_the_routers_calls_run_in_the_engine(run_dir, tmp_path):
    out = tmp_path / "calls"
    out.mkdir()
    for name in ("teacher.json", "teacher.safetensors", "rollouts.npz", "saliency.npz",
                 "masking.json", "regimes.npz", "regimes.json"):
        shutil.copyfile(run_dir / name, out / name)
    assert main(["graph", "synth", *TINY, "--out", str(out), "--k", "2", "--horizon", "4",
                 "--specialist-data", "calls"]) == 0
    distill = json.loads((out / "units" / "distill.json").read_text())
    assert distill["specialist_data"] == "calls"
    assert sum(distill["specialist_frames_pct"]) == pytest.approx(100, abs=0.2)
    assert json.loads((out / "eval.json").read_text())["episodes"] == 2


def test_returns_to_go_restart_at_every_episode():
    rewards = np.array([0.0, 0.0, 1.0, 0.0, 0.5], np.float32)
    episode = np.array([0, 0, 0, 1, 1])
    g = returns_to_go(rewards, episode, 0.5)
    assert g.tolist() == [0.25, 0.5, 1.0, 0.25, 0.5]


def test_pretrained_value_heads_fit_the_returns_and_can_be_left_out(run_dir, tmp_path):
    """With value pretraining the units' critics start near the teacher's returns to go."""
    import torch

    from trainer.lab.synthesis import export
    from trainer.lab.synthesis.rollouts import load
    from trainer.library.routing.nets import grid_tensor

    data = load(run_dir / "rollouts.npz")
    g = returns_to_go(data["rewards"], data["episode"], 0.99)
    x = grid_tensor(data["obs"])
    n_act = data["teacher_logp"].shape[1]
    errors = {}
    for flag in ("on", "off"):
        out = tmp_path / flag
        out.mkdir()
        for name in ("teacher.json", "teacher.safetensors", "rollouts.npz", "saliency.npz",
                     "masking.json", "regimes.npz", "regimes.json"):
            shutil.copyfile(run_dir / name, out / name)
        extra = [] if flag == "on" else ["--no-pretrain-values"]
        assert main(["graph", "synth", *TINY, "--out", str(out), "--k", "2", "--horizon", "4",
                     "--distill-updates", "200", "--finetune-steps", "0", *extra]) == 0
        router = export.load_net(out / "units" / "router.safetensors", 2)
        with torch.no_grad():
            errors[flag] = float(((router(x)[1].numpy() - g) ** 2).mean())
        doc = json.loads((out / "units" / "distill.json").read_text())
        assert (doc["value_pretraining"] == "none") == (flag == "off")
        assert export.load_net(out / "units" / "expert0.safetensors", n_act) is not None
    assert errors["on"] < 0.5 * errors["off"]


def test_call_labels_hold_the_routers_choice_for_each_h_step_call():
    # two episodes (5 and 4 frames); the router's choice per frame; H = 2
    t = np.array([0, 1, 2, 3, 4, 0, 1, 2, 3])
    choice = np.array([1, 0, 0, 1, 1, 0, 1, 1, 0])
    assert call_labels(choice, t, 2).tolist() == [1, 1, 0, 0, 1, 0, 0, 1, 1]
    assert call_labels(choice, t, 1).tolist() == choice.tolist()
    with pytest.raises(ValueError, match="horizon = 0: below the limit 1"):
        call_labels(choice, t, 0)


@pytest.mark.parametrize("condition", ["mono-std", "hmm"])
def test_baseline_conditions_reuse_the_teacher_and_run(run_dir, tmp_path, condition):
    import shutil

    out = tmp_path / condition
    out.mkdir()
    for name in ("teacher.json", "teacher.safetensors", "rollouts.npz", "saliency.npz",
                 "masking.json"):
        shutil.copyfile(run_dir / name, out / name)
    assert main(["graph", "synth", *TINY, "--out", str(out), "--k", "2", "--horizon", "4",
                 "--condition", condition]) == 0
    distill = json.loads((out / "units" / "distill.json").read_text())
    regimes = json.loads((out / "regimes.json").read_text())
    if condition == "mono-std":  # one student, as many parameters as 2 specialists + router
        assert distill["k"] == 1 and distill["hidden"] > 64
        assert abs(distill["params_experts"] - distill["params_pool"]) \
            < 0.02 * distill["params_pool"]
    else:
        assert regimes["method"] == "hmm" and distill["k"] == 2
    assert json.loads((out / "eval.json").read_text())["episodes"] == 2


def test_smoothing_majority_then_min_segment():
    labels = np.array([0, 0, 1, 0, 0, 0, 2, 2, 0, 0, 1, 1, 1, 1])
    assert majority_filter(labels).tolist()[:6] == [0, 0, 0, 0, 0, 0]
    merged = merge_short(np.array([0, 0, 0, 1, 1, 0, 0, 0, 0]))
    assert merged.tolist() == [0] * 9
    out = smooth(labels, np.zeros(len(labels), int))
    runs = np.diff(np.flatnonzero(np.r_[True, out[1:] != out[:-1], True]))
    assert runs.min() >= 3


@pytest.mark.parametrize("argv, needle", [
    (["--env", "Pendulum-v1"], "--env='Pendulum-v1': action space Box"),
    (["--env", ENV, "--k", "7"], "argument --k: 7 is outside the allowed range [2, 6]"),
    (["--env", ENV, "--k", "1"], "argument --k: 1 is outside the allowed range [2, 6]"),
    (["--env", ENV, "--load-balance", "20"], "load_balance=20.0 is outside the range [0, 10]"),
])
def test_bad_input_is_one_line(argv, needle, tmp_path, capsys):
    status, _, err = call(["graph", "synth", *argv, "--out", str(tmp_path / "o")], capsys)
    assert status == 2 and needle in one_line(err)


def test_teacher_of_the_wrong_kind_is_one_line(tmp_path, capsys):
    from stable_baselines3 import PPO

    from trainer.library.run_files import save_policy

    junk = tmp_path / "junk.json"
    junk.write_text("not a model")
    (tmp_path / "pickle.zip").write_text("an SB3 zip alone")
    cartpole = tmp_path / "cartpole.json"
    save_policy(PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=32, batch_size=32,
                    device="cpu", seed=0), cartpole)
    for path, needle in ((junk, "not JSON"), (tmp_path / "pickle.zip", "--trust-pickle"),
                         (cartpole, "observes Box(4,)"),
                         (tmp_path / "missing.zip", "no such file")):
        status, _, err = call(["graph", "synth", "--env", ENV, "--teacher", str(path),
                               "--out", str(tmp_path / "o")], capsys)
        line = one_line(err)
        assert status == 2 and "--teacher=" in line and needle in line, line


def test_config_refuses_k_out_of_range():
    with pytest.raises(ValueError, match=r"k=9 is outside the allowed range \[2, 6\]"):
        SynthConfig(env=ENV, out="x", k=9).validate()
