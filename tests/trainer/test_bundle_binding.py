"""A bundle is bound to its head: `pinfactory device run` with a bundle `pinfactory export`
wrote from the run that `pinfactory serve` serves gets actions; one of the same encoder with
other weights (another seed) or of another preset is refused before any packet, in one line
naming both encoder hashes, on the device (exit 2) and in the server's log; a device from
before bundle claims is still served, with a warning in the server's log. A NEXUS hub that
refuses the device's NKey is one line and exit 2 too, at once."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest
from PIL import Image

from bridge import Data, ErrorCode, FeatureMap, RemoteError, connect_tcp
from device.command_line import main
from shaders.compiler import compile_encoder
from shaders.encoder_file import EncoderFile
from shaders.spec import get_preset
from shaders.weights import random_weights
from tests.device.run_support import emulated_device_toml
from tests.trainer.nexus_support import NEEDS_NATS, make_hub
from trainer.hosts.emulation.loop import start_policy_server
from trainer.library.training import TrainConfig, train


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A trained run, the bundles of three devices, and `pinfactory serve RUN` in split mode."""
    out = tmp_path_factory.mktemp("bound")
    train(TrainConfig(steps=128, out=str(out / "run"), n_envs=2, progress=False,
                      tensorboard=False))
    assert main(["export", str(out / "run"), "--profile", "llvmpipe",
                 "--out", str(out / "own")]) == 0
    saved = EncoderFile.load(out / "run")
    other_seed = random_weights(saved.spec, np.random.default_rng(1))
    compile_encoder(saved.spec, other_seed, "llvmpipe").write(out / "other-seed")
    wide = get_preset("miniconv-16")
    compile_encoder(wide, random_weights(wide, np.random.default_rng(0)),
                    "llvmpipe").write(out / "miniconv-16")
    hashes = {"run": saved.encoder_hash[:12],
              "other-seed": EncoderFile(saved.spec, other_seed).encoder_hash[:12]}
    Image.new("RGB", (160, 120), (30, 60, 90)).save(out / "screen.png")
    with start_policy_server(out / "run", "split") as server:
        yield out, server, hashes


def split_config(out, port: int, bundle: str):
    path = out / f"{bundle}.toml"
    path.write_text(f"""
[server]
port = {port}
device_id = "pi-01"
[encoder]
bundle = "{out / bundle}"
executor = "numpy"
[capture]
type = "images"
paths = ["{out / 'screen.png'}"]
fps = 200
[control]
deadline_ms = 5000
[actuator]
type = "log"
""")
    return path


def test_the_bundle_exported_from_the_served_run_gets_actions(served, capsys):
    out, server, hashes = served
    assert server.ready["encoder"] == hashes["run"]  # the ready line names what it serves
    assert main(["device", "run", "--config", str(split_config(out, server.port, "own")),
                 "--decisions", "5"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["actions"] == 5


@pytest.mark.parametrize("bundle", ["other-seed", "miniconv-16"])
def test_a_bundle_of_another_encoder_is_refused_naming_both_hashes(served, capsys, bundle):
    out, server, hashes = served
    device = hashes.get(bundle)  # miniconv-16's is read from the line
    t0 = time.monotonic()
    status = main(["device", "run", "--config", str(split_config(out, server.port, bundle)),
                   "--decisions", "5"])
    assert status == 2 and time.monotonic() - t0 < 4.0
    captured = capsys.readouterr()
    assert captured.out == ""
    (line,) = captured.err.strip().splitlines()
    assert line.startswith("pinfactory device run: error: the policy server refused this "
                           "device (BUNDLE_REFUSED): bundle refused: the device's encoder ")
    assert f"(llvmpipe bundle) is not encoder {hashes['run']} of {out / 'run'}" in line
    if device is not None:
        assert f"encoder {device} (llvmpipe bundle)" in line
    assert line.endswith("[encoder] bundle must be exported from the run the server serves "
                         "(`pinfactory export RUN`)")
    shown = line.split("the device's encoder ", 1)[1][:12]
    logged = [ln for ln in server.stderr_text().splitlines() if "refusing" in ln and shown in ln]
    assert logged and hashes["run"] in logged[-1]  # the server's log names both as well


def test_a_device_from_before_bundle_claims_is_served_with_a_warning(served):
    out, server, hashes = served

    async def old_device():
        conn = await connect_tcp("127.0.0.1", server.port, device_id="old-pi", key=None)
        features = FeatureMap(np.zeros((4, 11, 11), np.uint8), 1 / 255)
        action = await conn.request(Data(0, 1, features), timeout=10)
        await conn.close()
        conn = await connect_tcp("127.0.0.1", server.port, device_id="old-pi-16", key=None)
        with pytest.raises(RemoteError) as refused:  # a miniconv-16 feature map
            await conn.request(Data(0, 1, FeatureMap(np.zeros((16, 11, 11), np.uint8), 1.0)),
                               timeout=10)
        await conn.close()
        return action, refused.value

    action, refused = asyncio.run(old_device())
    assert action.value in (0, 1)
    assert refused.code == ErrorCode.BUNDLE_REFUSED and refused.final
    assert "feature map shape (16, 11, 11) does not match the policy's (4, 11, 11)" in \
        refused.message and hashes["run"] in refused.message
    log = server.stderr_text()
    assert "device 'old-pi' (127.0.0.1:" in log and "announced no encoder bundle" in log


@NEEDS_NATS
def test_a_nkey_the_hub_refuses_is_one_line_and_exit_2(tmp_path, capsys):
    from trainer.services.nexus.hub import new_seed

    hub = make_hub(tmp_path / "hub")
    stranger = tmp_path / "stranger.nk"
    stranger.write_text(new_seed()[0] + "\n")
    stranger.chmod(0o600)
    with hub:
        config = emulated_device_toml(tmp_path, 7600, '[actuator]\ntype = "log"\n')
        config.write_text(config.read_text().replace("[server]\nport = 7600\n", (
            f'[server]\ntransport = "nexus"\nhub = "{hub.url}"\ndevice_id = "pi-01"\n'
            f'hub_seed_file = "{stranger}"\n')))
        t0 = time.monotonic()
        status = main(["device", "run", "--config", str(config), "--decisions", "5"])
        assert status == 2 and time.monotonic() - t0 < 5.0
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"pinfactory device run: error: hub {hub.url} refused the NKey of "
                           f"'pi-01' (seed file {stranger}): nats: ")
    assert "uthorization" in line and "[server] hub_seed_file must be" in line
