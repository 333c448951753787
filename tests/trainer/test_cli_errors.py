"""The commonest mistakes end in one line on stderr and exit status 2, through the real CLI."""

from __future__ import annotations

import argparse
import errno
import os
import signal
import socket
import subprocess
import sys
import time
from importlib import metadata

import gymnasium as gym
import pytest

from device.command_line import describe_error, main
from tests.trainer.cli_support import call, one_line
from trainer.commands.options import port_number
from trainer.library.training import ACTION_SPACES, TASK_ACTIONS, TrainConfig, random_return

CLI = [sys.executable, "-m", "device.command_line"]




@pytest.fixture(scope="module")
def state_model(tmp_path_factory):
    """An (untrained) SB3 model of state CartPole: observes Box(4,), acts in Discrete(2)."""
    from stable_baselines3 import PPO

    from trainer.library.run_files import save_policy

    path = tmp_path_factory.mktemp("model") / "cartpole.zip"
    model = PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=32, batch_size=32, seed=0,
                device="cpu")
    model.save(path)
    save_policy(model, path)  # cartpole.json + cartpole.safetensors, which the units read
    return path


GRAPH = """
[graph]
root = "manager"
[units.manager]
kind = "rule"
entry = "trainer.library.graph.rules:cartpole_manager"
edges = ["stabiliser", "recenter"]
[units.stabiliser]
kind = "sb3"
path = "{model}"
k_max = 5
[units.recenter]
kind = "rule"
entry = "trainer.library.graph.example:recenter"
k_max = 5
placement = "{placement}"
[env]
id = "{env}"
"""


def test_port_in_use_is_one_line():
    with socket.socket() as busy, socket.socket() as second:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(OSError) as info:
            second.bind(("127.0.0.1", port))
    assert info.value.errno == errno.EADDRINUSE
    args = argparse.Namespace(host="127.0.0.1", port=port)
    assert describe_error(info.value, args) == f"port {port} is already in use on 127.0.0.1"
    asyncio_style = OSError(errno.EADDRINUSE, "error while attempting to bind on address "
                                              f"('0.0.0.0', {port}): address already in use")
    assert describe_error(asyncio_style, args) == f"port {port} is already in use on 0.0.0.0"


def test_serve_on_a_port_in_use_is_one_line(tmp_path, capsys):
    run = _pixel_run(tmp_path)
    capsys.readouterr()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        status, err = call(["serve", str(run), "--port", str(port)], capsys)
    line = one_line(err)
    assert status == 2
    assert line.startswith("pinfactory serve: error:") and str(port) in line and "in use" in line


def _pixel_run(tmp_path):
    from trainer.library.training import TrainConfig, train

    cfg = TrainConfig(steps=64, n_envs=1, out=str(tmp_path / "run"), progress=False,
                      tensorboard=False)
    return train(cfg)[1]


@pytest.mark.parametrize("port", ["99999", "-1", "7600x"])
def test_bad_port_numbers_are_one_argparse_line(port, capsys):
    status, err = call(["serve", "run", "--port", port], capsys)
    line = one_line(err)
    assert status == 2 and line.startswith("pinfactory serve: error: argument --port:")
    assert port in line
    with pytest.raises(argparse.ArgumentTypeError, match=r"allowed range|not an integer"):
        port_number(port)


def test_overflow_from_a_bind_is_one_line():
    with socket.socket() as s, pytest.raises(OverflowError) as info:
        s.bind(("127.0.0.1", 99999))
    assert "port must be 0-65535" in describe_error(info.value, argparse.Namespace())


def test_algorithm_and_action_space_mismatch(capsys):
    status, err = call(["train", "--algo", "dqn", "--task", "pendulum"], capsys)
    assert status == 2
    assert one_line(err) == ("pinfactory train: error: dqn needs a discrete action space; "
                             "pendulum's is continuous (Box); use sac, ddpg, td3, ppo or a2c")
    status, err = call(["train", "--algo", "sac", "--env", "cartpole"], capsys)
    assert status == 2 and "sac needs a continuous action space; cartpole's is discrete" in err
    assert "use dqn, ppo or a2c" in one_line(err)


@pytest.mark.parametrize("task", sorted(TASK_ACTIONS))
def test_action_space_table_matches_the_environments(task):
    from trainer.library.pixel_envs import make_pixel_env

    env = make_pixel_env(task)
    kind, name = TASK_ACTIONS[task]
    assert type(env.action_space).__name__ == name
    assert kind == ("discrete" if isinstance(env.action_space, gym.spaces.Discrete)
                    else "continuous")
    env.close()
    for algo, kinds in ACTION_SPACES.items():
        cfg = TrainConfig(algo=algo, task=task)
        if kind in kinds:
            cfg.validate()
        else:
            with pytest.raises(ValueError, match=f"{algo} needs a"):
                cfg.validate()


def test_train_refuses_an_earlier_run_without_force(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "model.zip").write_bytes(b"earlier")
    status, err = call(["train", "--steps", "64", "--out", str(out)], capsys)
    assert status == 2 and one_line(err) == (f"pinfactory train: error: --out {out}: holds an "
                                             "earlier run; give --force to write over it, or "
                                             "another --out")
    assert (out / "model.zip").read_bytes() == b"earlier"


@pytest.mark.parametrize("env_id, shown", [("CartPole-v9", "version `v9`"),
                                           ("Cartpol-v1", "Did you mean: `CartPole`")])
def test_unknown_environment_id(env_id, shown, tmp_path, state_model, capsys):
    config = tmp_path / "graph.toml"
    config.write_text(GRAPH.format(model=state_model, placement="device", env=env_id))
    status, err = call(["graph", "run", str(config), "--episodes", "1"], capsys)
    line = one_line(err)
    assert status == 2 and f"[env] id = {env_id!r}" in line and shown in line
    with pytest.raises(gym.error.Error) as info:
        gym.make(env_id)
    assert shown in describe_error(info.value, argparse.Namespace())


@pytest.mark.parametrize("placement", ["device", "desktop"])
def test_graph_unit_whose_model_does_not_fit(placement, tmp_path, state_model, capsys):
    config = tmp_path / "graph.toml"
    config.write_text(GRAPH.format(model=state_model, placement=placement,
                                   env="MountainCar-v0"))
    status, err = call(["graph", "run", str(config), "--mode", "split", "--episodes", "1"],
                       capsys)
    assert status == 2
    assert one_line(err) == (f"pinfactory graph run: error: unit 'stabiliser': model "
                             f"{state_model} observes Box(4,), but MountainCar-v0 gives Box(2,)")


def test_file_errors_name_the_file(tmp_path, capsys):
    folder = tmp_path / "keys.json"
    folder.mkdir()
    status, err = call(["keys", "new", "--device", "pi-01", "--out", str(folder),
                        "--device-key-file", str(tmp_path / "d.key"), "--force"], capsys)
    assert status == 2 and one_line(err) == (f"pinfactory keys new: error: {folder}: "
                                             "Is a directory")
    status, err = call(["export", str(tmp_path / "nope"), "--out", str(tmp_path / "b")], capsys)
    assert status == 2 and str(tmp_path / "nope") in one_line(err)


def test_usage_errors_are_one_line(capsys):
    status, err = call(["train", "--steps", "ten"], capsys)
    assert status == 2 and one_line(err).startswith("pinfactory train: error: argument --steps")
    status, err = call(["device", "bench"], capsys)
    assert status == 2 and "pinfactory device bench: error:" in one_line(err)


@pytest.mark.parametrize("argv", [["-v", "train", "--algo", "dqn", "--task", "pendulum"],
                                  ["train", "--algo", "dqn", "--task", "pendulum", "-v"]])
def test_verbose_adds_the_traceback(argv, capsys):
    status, err = call(argv, capsys)
    assert status == 2 and "Traceback" in err
    assert err.strip().splitlines()[-1].startswith("pinfactory train: error: dqn needs")


@pytest.mark.parametrize("bug", [TypeError, KeyError, NotImplementedError])
def test_bugs_keep_their_traceback(bug, monkeypatch):
    import trainer.commands.export as export

    def broken(args):
        raise bug("a bug")

    monkeypatch.setattr(export, "run", broken)
    with pytest.raises(bug, match="a bug"):
        main(["export", "run", "--out", "b"])


def test_interrupt_is_one_line_and_status_130(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([*CLI, "train", "--steps", "1000000", "--no-progress",
                             "--out", str(tmp_path / "run")],
                            stderr=subprocess.PIPE, text=True, env=env)
    first = proc.stderr.readline()  # the "training ..." log line: training has begun
    assert "training PPO" in first
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(60) == 130
    assert one_line(rest).startswith("pinfactory train: interrupted at step ")  # and saved


def test_version_and_defaults_in_help(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"pinfactory {metadata.version('pinfactory')}"
    with pytest.raises(SystemExit):
        main(["device", "bench", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "timed frames (default: 200)" in text


def test_random_play_is_seeded_and_near_the_known_figure():
    first = random_return("cartpole")
    assert first == random_return("cartpole")
    assert 12 < first < 40  # random CartPole lasts about 22 steps
    assert -1800 < random_return("pendulum", episodes=2) < -600
