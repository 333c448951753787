"""Train + eval smoke: a tiny PPO run, then the policy served by a separate process over the
bridge, through the wall-clock shim, beside the virtual-clock modes."""

from __future__ import annotations

import argparse
import json
import os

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


def test_scheduled_plans_land_on_time_in_both_clocks(tmp_path) -> None:
    out = tmp_path / "runs" / "sched"
    assert run(["train", "--regime", "full", "--env", "cartpole", "--seeds", "0",
                "--steps", "256", "--n-envs", "2", "--out", str(out), "--quiet",
                "--action-schedule-ms", "100", "--plan-length", "3"]) == 0
    cfg = json.loads((out / "seed0" / "config.json").read_text())
    assert cfg["action_schedule_ms"] == 100 and cfg["plan_length"] == 3
    assert cfg["plan_credit"] == "acted" and cfg["algo"] == "PlanPPO"
    assert run(["eval", str(out), "--episodes", "2", "--rt-episodes", "2",
                "--rt-max-steps", "20", "--modes", "sim-net", "rt-ethernet"]) == 0
    modes = json.loads((out / "seed0" / "eval.json").read_text())["modes"]
    # every applied decision, virtual or real, acted on an observation sent 100 ms earlier
    assert modes["sim-net"]["latency_p50_ms"] == 100.0
    assert 99.0 <= modes["rt-ethernet"]["latency_p50_ms"] <= 112.0
    # a later evaluation in another mode keeps the modes already recorded
    assert run(["eval", str(out), "--episodes", "2", "--modes", "sim-clean"]) == 0
    after = json.loads((out / "seed0" / "eval.json").read_text())["modes"]
    assert set(after) == {"sim-net", "rt-ethernet", "sim-clean"}
    assert after["sim-net"] == modes["sim-net"]
    assert modes["rt-ethernet"]["decisions_timed"] > 0
    # an evaluation with other actions starts the record afresh instead of mixing the two
    assert run(["eval", str(out), "--episodes", "2", "--modes", "sim-net",
                "--actions", "sampled"]) == 0
    sampled = json.loads((out / "seed0" / "eval.json").read_text())
    assert sampled["actions"] == "sampled" and set(sampled["modes"]) == {"sim-net"}


def test_sampled_actions_are_drawn_reproducibly_and_greedy_ones_are_fixed(tmp_path) -> None:
    import numpy as np
    import pytest

    from trainer.lab.calf.calf_envs import env_spec
    from trainer.lab.calf.policy import PolicyRunner

    out = tmp_path / "runs" / "tiny"
    assert run(["train", "--regime", "baseline", "--seeds", "0", "--steps", "64", "--n-envs",
                "1", "--set", "n_steps=64", "--out", str(out), "--quiet"]) == 0
    spec = env_spec("cartpole")
    assert spec.eval_actions == "greedy" and env_spec("doorkey").eval_actions == "sampled"
    model = out / "seed0" / "model.zip"
    obs = np.zeros(PolicyRunner(model, spec).model.observation_space.shape, np.float32)

    def draws(runner: PolicyRunner, seed: int) -> list[int]:
        runner.reset(seed=seed)
        return [runner.act(obs) for _ in range(40)]

    greedy = PolicyRunner(model, spec)
    assert greedy.actions == "greedy" and len(set(draws(greedy, 0))) == 1
    sampled = PolicyRunner(model, spec, "sampled")
    first = draws(sampled, 7)
    # an untrained policy is close to uniform: both actions show up
    assert set(first) == {0, 1} and draws(sampled, 7) == first != draws(sampled, 8)
    with pytest.raises(ValueError, match="actions='best' is not one of greedy, sampled"):
        PolicyRunner(model, spec, "best")


def test_train_rejects_a_plan_without_a_schedule(tmp_path) -> None:
    import pytest

    with pytest.raises(ValueError, match=r"plan_length=2 .*without an action schedule"):
        run(["train", "--regime", "full", "--seeds", "0", "--steps", "64", "--plan-length", "2",
             "--out", str(tmp_path)])


def _namespaces_work() -> bool:
    from trainer.library.net.netns import NetnsLink, NetnsUnavailable

    try:
        with NetnsLink(prefix="pfcalftest"):
            return True
    except (NetnsUnavailable, FileNotFoundError):
        return False


def test_real_time_modes_across_network_namespaces(tmp_path) -> None:
    import pytest

    if not _namespaces_work():
        pytest.skip("network namespaces need root and iproute2")
    out = tmp_path / "runs" / "ns"
    assert run(["train", "--regime", "baseline", "--seeds", "0", "--steps", "128", "--n-envs",
                "2", "--out", str(out), "--quiet"]) == 0
    assert run(["eval", str(out), "--episodes", "1", "--rt-episodes", "2", "--rt-max-steps", "5",
                "--modes", "rt-wifi-normal", "--link", "netns"]) == 0
    mode = json.loads((out / "seed0" / "eval.json").read_text())["modes"]["rt-wifi-normal"]
    assert mode["link"] == "netns" and mode["episodes"] == 2 and mode["return"] == 5.0
    # the environment ran in the device namespace and still wrote its traces here
    assert (out / "seed0" / "traces" / "rt-wifi-normal" / "uplink.jsonl").stat().st_size > 0
    from trainer.library.net.netns import list_namespaces

    assert not [ns for ns in list_namespaces() if ns.startswith(f"pfcalf{os.getpid()}-")]
