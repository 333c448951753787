"""Train + eval smoke: a tiny PPO run, then the policy served by a separate process over the
bridge, through the wall-clock shim, beside the virtual-clock modes."""

from __future__ import annotations

import argparse
import json

from trainer.commands import calf


def run(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    calf.add_arguments(p)
    return calf.run(p.parse_args(argv))


def test_train_then_eval_through_bridge_and_shim(tmp_path, capsys) -> None:
    out = tmp_path / "runs" / "full"
    assert run(["train", "--regime", "full", "--env", "cartpole", "--seeds", "0",
                "--steps", "256", "--n-envs", "2", "--out", str(out), "--quiet"]) == 0
    cfg = json.loads((out / "seed0" / "config.json").read_text())
    assert cfg["regime"] == "full" and cfg["steps"] == 256 and cfg["algo"] == "PPO"
    assert (out / "seed0" / "model.zip").stat().st_size > 0

    assert run(["eval", str(tmp_path / "runs"), "--episodes", "2", "--rt-episodes", "2",
                "--rt-max-steps", "2", "--modes", "sim-clean", "sim-net", "rt-ethernet",
                "rt-wifi-degraded"]) == 0
    modes = json.loads((out / "seed0" / "eval.json").read_text())["modes"]
    assert set(modes) == {"sim-clean", "sim-net", "rt-ethernet", "rt-wifi-degraded"}
    for mode in ("rt-ethernet", "rt-wifi-degraded"):
        # Two capped episodes, each of two real-time steps, every one rewarded.
        assert modes[mode]["episodes"] == 2 and modes[mode]["return"] == 2.0
        traces = out / "seed0" / "traces" / mode
        uplink = [json.loads(line) for line in (traces / "uplink.jsonl").open()]
        downlink = [json.loads(line) for line in (traces / "downlink.jsonl").open()]
        # each episode sent its reset observation and 1 step's; the policy answered each
        assert len(uplink) >= 4 and len(downlink) >= 2
        assert all(r["latency_ms"] >= 0 for r in downlink)
    assert modes["sim-net"]["latency_p50_ms"] >= 40.0
    assert "Wi-Fi-D" in capsys.readouterr().out
    summary = json.loads((tmp_path / "runs" / "eval_summary.json").read_text())
    assert "cartpole/full" in summary["return"]
