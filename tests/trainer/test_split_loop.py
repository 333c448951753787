"""The full loop on loopback: a policy server process, the emulated device with the GL encoder
and HID gadget, and the emulated host that only sees HID reports."""

import pytest

from shaders.compiler import compile_encoder
from shaders.encoder_file import EncoderFile
from trainer.hosts.emulation.loop import policy_server, run_emulated_device, write_keys
from trainer.library.training import TrainConfig, train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("loop")
    train(TrainConfig(steps=128, out=str(out / "run"), n_envs=2, progress=False,
                      tensorboard=False))
    saved = EncoderFile.load(out / "run")
    compile_encoder(saved.spec, saved.weights, "llvmpipe").write(out / "bundle")
    return out


def test_split_and_server_only_play_the_same_game(trained):
    keys, key = write_keys(trained)
    results = {}
    for mode in ("split", "server-only"):
        with policy_server(trained / "run", mode, keys) as port:
            results[mode] = run_emulated_device(port, key, mode, trained / "bundle", 40,
                                                deadline_s=5.0)
    split, base = results["split"], results["server-only"]
    for r in (split, base):
        assert r.decisions == 40 and r.stats["actions"] == 40 and r.timeouts == 0
        assert r.episodes >= 1  # the host stepped CartPole from key presses to a game over
    assert split.bytes_per_decision == 4 * 11 * 11
    assert base.bytes_per_decision == 400 * 600 * 4
    # Same policy, same seed: the GL encoder on the device decides as the server does.
    assert split.mean_return == base.mean_return
