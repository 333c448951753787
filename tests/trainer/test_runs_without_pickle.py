"""A run directory is data: every loader reads the policy from ``model.json`` +
``model.safetensors`` and never unpickles an SB3 ``model.zip`` unless told to trust it
(issue 27, finding 4)."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.trainer.cli_support import call, one_line
from trainer.library.run_files import PickleRefused, load_policy, policy_files
from trainer.library.training import TrainConfig, train


class _Payload:
    """Unpickling this writes ``marker``: what a crafted model.zip does to whoever loads it."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def craft_zip(path: Path, marker: Path) -> Path:
    """An SB3-looking ``model.zip`` whose ``data`` field is a cloudpickle payload."""
    blob = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    field = {":type:": "<class 'type'>", ":serialized:": blob}
    data = {"policy_class": field, "observation_space": field, "action_space": field}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("_stable_baselines3_version", "2.9.2")
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    train(TrainConfig(steps=128, out=str(out), n_envs=2, progress=False, tensorboard=False))
    return out


@pytest.fixture
def crafted(run_dir, tmp_path) -> tuple[Path, Path]:
    """A copy of a real run whose policy is only a crafted model.zip, and the marker path."""
    out = tmp_path / "crafted"
    shutil.copytree(run_dir, out)
    for f in policy_files(out)[:2]:
        f.unlink()
    marker = tmp_path / "marker"
    craft_zip(out / "model.zip", marker)
    return out, marker


def test_train_writes_the_policy_as_safetensors_and_json(run_dir):
    doc = json.loads((run_dir / "model.json").read_text())
    assert doc["format"] == "pinfactory-policy" and doc["algorithm"] == "PPO"
    assert doc["policy_class"] == "stable_baselines3.common.policies:ActorCriticCnnPolicy"
    params = doc["policy"]
    extractor = params["features_extractor_class"]["__class__"]
    assert extractor == "trainer.library.extractor:MiniConvExtractor"
    assert params["features_extractor_kwargs"] == {"preset": "miniconv-4", "features_dim": 256}
    assert params["observation_space"]["__space__"]["type"] == "Box"
    assert (run_dir / "model.safetensors").stat().st_size > 0


def test_served_from_safetensors_acts_as_the_sb3_model_it_was_saved_from(run_dir):
    from stable_baselines3 import PPO

    from trainer.library.serve.heads import PolicyHead

    sb3 = PPO.load(run_dir / "model.zip", device="cpu")
    head = PolicyHead.load(run_dir)
    assert not hasattr(head.model, "learn")  # rebuilt from JSON, not SB3's algorithm
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (32, *sb3.observation_space.shape), np.uint8)
    expected, _ = sb3.predict(obs, deterministic=True)
    got, _ = head.model.predict(obs, deterministic=True)
    assert np.array_equal(got, expected)
    stacks = obs.transpose(0, 2, 3, 1)  # what the server-only handler feeds
    assert np.array_equal(head.act_observations(stacks), expected)
    sd_a, sd_b = sb3.policy.state_dict(), head.policy.state_dict()
    assert sd_a.keys() == sd_b.keys() and all((sd_a[k] == sd_b[k]).all() for k in sd_a)


def test_serve_refuses_a_crafted_model_zip_without_running_it(crafted, capsys):
    run, marker = crafted
    status, err = call(["serve", str(run), "--port", "0"], capsys)
    assert status == 2
    line = one_line(err)
    assert "model.zip" in line and "--trust-pickle" in line and "pinfactory convert" in line
    assert not marker.exists()


def test_every_loader_refuses_the_crafted_zip(crafted, tmp_path):
    import gymnasium as gym

    from trainer.lab.calf.calf_envs import env_spec
    from trainer.lab.calf.policy import PolicyRunner
    from trainer.lab.synthesis.teacher import load_teacher as synth_teacher
    from trainer.library.graph.build import build_unit, check_fits
    from trainer.library.graph.graph_spec import UnitSpec
    from trainer.library.serve.heads import PolicyHead

    run, marker = crafted
    zip_path = run / "model.zip"
    unit = UnitSpec("u", kind="sb3", options={"path": "model.zip"})
    env = gym.make("CartPole-v1")
    loaders = {
        "serve": lambda: PolicyHead.load(run),
        "graph unit": lambda: build_unit(unit, run),
        "graph check": lambda: check_fits(unit, run, env, "CartPole-v1"),
        "calf policy": lambda: PolicyRunner(zip_path, env_spec("cartpole")),
        "synth teacher": lambda: synth_teacher(zip_path, "MiniGrid-Empty-5x5-v0"),
        "loader": lambda: load_policy(run),
    }
    for what, load in loaders.items():
        with pytest.raises(PickleRefused, match="--trust-pickle"):
            load()
        assert not marker.exists(), what
    env.close()


def test_distillation_and_calf_init_refuse_the_crafted_zip(crafted, tmp_path):
    from trainer.lab.calf.calf_training import CalfTrainConfig, train_calf
    from trainer.lab.distillation.state_distill import load_teacher

    run, marker = crafted
    with pytest.raises(ValueError, match="--trust-pickle"):
        load_teacher("pendulum", run / "model.zip")
    (run / "config.json").write_text(json.dumps(
        {"env": "cartpole", "regime": "baseline", "seed": 0, "steps": 64}))
    cfg = CalfTrainConfig(env="cartpole", regime="baseline", seed=0, steps=64, n_envs=1,
                          hyperparameters={"n_steps": 64}, init_from=str(run))
    with pytest.raises(PickleRefused, match="--trust-pickle"):
        train_calf(cfg, tmp_path / "more", progress=False)
    assert not marker.exists()


def test_trust_pickle_loads_an_sb3_model_zip(run_dir, tmp_path, capsys):
    from trainer.library.graph.build import build_unit
    from trainer.library.graph.graph_spec import UnitSpec
    from trainer.library.serve.heads import PolicyHead

    old = tmp_path / "old"  # a run from before model.json: SB3's zip only
    shutil.copytree(run_dir, old)
    for f in policy_files(old)[:2]:
        f.unlink()
    with pytest.raises(PickleRefused):
        PolicyHead.load(old)
    head = PolicyHead.load(old, trust_pickle=True)
    assert hasattr(head.model, "learn")  # SB3's own algorithm, unpickled
    unit = build_unit(UnitSpec("u", kind="sb3", options={"path": "model.zip"}), old,
                      trust_pickle=True)
    obs = np.zeros(head.model.observation_space.shape, np.uint8)
    assert unit.model.predict(obs, deterministic=True)[0] == \
        PolicyHead.load(run_dir).model.predict(obs, deterministic=True)[0]
    # converting once makes it data: the loaders then read the new files without the flag
    status, err = call(["convert", str(old / "model.zip")], capsys)
    assert status == 2 and "--trust-pickle" in one_line(err)
    assert call(["convert", str(old / "model.zip"), "--trust-pickle"], capsys)[0] == 0
    assert not hasattr(PolicyHead.load(old).model, "learn")


def test_a_calf_policy_from_safetensors_acts_as_the_sb3_model(tmp_path):
    from stable_baselines3 import PPO

    from trainer.lab.calf.calf_envs import env_spec
    from trainer.lab.calf.calf_training import CalfTrainConfig, train_calf
    from trainer.lab.calf.policy import PolicyRunner

    cfg = CalfTrainConfig(env="cartpole", regime="baseline", seed=0, steps=64, n_envs=1,
                          hyperparameters={"n_steps": 64})
    out = train_calf(cfg, tmp_path / "calf", progress=False)
    assert (out / "model.json").is_file() and (out / "model.safetensors").is_file()
    runner = PolicyRunner(out / "model.zip", env_spec("cartpole"), "greedy")
    sb3 = PPO.load(out / "model.zip", device="cpu")
    obs = np.random.default_rng(1).normal(size=(64, *sb3.observation_space.shape))
    obs = obs.astype(np.float32)
    assert [runner.act(o) for o in obs] == [int(sb3.predict(o, deterministic=True)[0])
                                             for o in obs]
    # continuing from it reads the safetensors weights
    more = CalfTrainConfig(**(vars(cfg) | {"init_from": str(out)}))
    train_calf(more, tmp_path / "more", progress=False)


def test_manifests_naming_classes_outside_the_allowed_packages_are_refused(run_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(run_dir, bad)
    doc = json.loads((bad / "model.json").read_text())
    doc["policy"]["activation_fn"] = {"__class__": "os:system"}
    (bad / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="'os:system' is outside"):
        load_policy(bad)
    doc["policy"]["activation_fn"] = {"__class__": "trainer.library.run_files:load_policy"}
    (bad / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="is not a Module"):
        load_policy(bad)
