"""The starter files the commands make: keys, an example graph, a train run's summary."""

from __future__ import annotations

import asyncio
import json
import stat

import pytest

from bridge import KeyStore
from device.command_line import main


def test_keys_new_writes_one_key_for_the_server_and_the_device(tmp_path, capsys):
    store, device = tmp_path / "keys.json", tmp_path / "dev" / "device.key"
    assert main(["keys", "new", "--device", "pi-01", "--out", str(store),
                 "--device-key-file", str(device)]) == 0
    assert f"wrote {store}" in capsys.readouterr().out
    key = bytes.fromhex(device.read_text().strip())
    assert len(key) == 32 and dict(KeyStore.load(store)) == {"pi-01": key}
    assert json.loads(store.read_text()) == {"devices": {"pi-01": key.hex()}}
    for path in (store, device):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
    # no overwrite without --force; with it, a fresh key in both files
    assert main(["keys", "new", "--device", "pi-02", "--out", str(store),
                 "--device-key-file", str(device)]) == 2
    assert "exists; give --force" in capsys.readouterr().err
    assert dict(KeyStore.load(store)) == {"pi-01": key}
    assert main(["keys", "new", "--device", "pi-02", "--out", str(store),
                 "--device-key-file", str(device), "--force"]) == 0
    new = bytes.fromhex(device.read_text().strip())
    assert new != key and dict(KeyStore.load(store)) == {"pi-02": new}


def test_keys_new_toml_store_and_one_file_for_both_refused(tmp_path, capsys):
    store = tmp_path / "keys.toml"
    assert main(["keys", "new", "--device", "pi-01", "--out", str(store),
                 "--device-key-file", str(tmp_path / "d.key")]) == 0
    assert list(KeyStore.load(store)) == ["pi-01"]
    assert main(["keys", "new", "--device", "x", "--out", str(tmp_path / "k"),
                 "--device-key-file", str(tmp_path / "k")]) == 2
    assert "give two files" in capsys.readouterr().err


def test_keys_authenticate_a_device_to_the_server(tmp_path):
    """The device's hex file and the server's store hold the same key: HELLO is accepted."""
    from bridge import connect_tcp, serve_tcp

    store, device = tmp_path / "keys.json", tmp_path / "device.key"
    assert main(["keys", "new", "--device", "pi-01", "--out", str(store),
                 "--device-key-file", str(device)]) == 0
    key = bytes.fromhex(device.read_text().strip())

    async def handler(session, packet):  # never asked: only the handshake is exercised
        raise AssertionError("no data expected")

    async def handshake() -> None:
        server = await serve_tcp("127.0.0.1", 0, handler, keys=KeyStore.load(store))
        async with server:
            client = await connect_tcp("127.0.0.1", server.port, device_id="pi-01", key=key)
            await client.close()
            with pytest.raises(Exception, match="(?i)auth"):
                await connect_tcp("127.0.0.1", server.port, device_id="pi-01", key=b"\0" * 32)

    asyncio.run(asyncio.wait_for(handshake(), 20))


def test_graph_example_runs_unchanged_and_plays_well(tmp_path, capsys):
    assert main(["graph", "example", "--out", str(tmp_path)]) == 0
    config = tmp_path / "graph.toml"
    assert f"wrote {config}" in capsys.readouterr().out
    trace = tmp_path / "trace.jsonl"
    assert main(["graph", "run", str(config), "--episodes", "2", "--trace", str(trace)]) == 0
    out = capsys.readouterr().out
    assert out.count("return 500.00") == 2  # the rule units balance CartPole to its limit
    events = [json.loads(line) for line in trace.read_text().splitlines()]
    assert {e.get("unit") for e in events} >= {"manager", "stabiliser", "recenter"}
    assert main(["graph", "example", "--out", str(tmp_path)]) == 2
    assert "exists; give --force" in capsys.readouterr().err


def test_train_replaces_an_earlier_run_only_with_force_and_reports_its_return(tmp_path,
                                                                               capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "model.zip").write_bytes(b"earlier")
    argv = ["train", "--steps", "64", "--n-envs", "1", "--no-progress", "--out", str(out)]
    assert main(argv) == 2
    assert (out / "model.zip").read_bytes() == b"earlier"
    capsys.readouterr()
    assert main([*argv, "--force"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == f"saved {out}/model.zip and {out}/encoder.json"
    assert lines[1].startswith(f"TensorBoard logs in {out}/tb") and (out / "tb").is_dir()
    assert lines[2].startswith("trained ")  # whole rollouts: at least --steps
    assert lines[3].startswith("final return ")
    assert lines[3].endswith("training episodes; random play ~25.6 over 10 seeded episodes, "
                             "max 500)")
    assert (out / "model.zip").read_bytes() != b"earlier"
