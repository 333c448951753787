"""The first conv's form is chosen by measurement, cached per machine and shape, and every form
computes the same stored values (gradients to float tolerance); config forces one."""

from __future__ import annotations

import json
import logging
import stat

import gymnasium as gym
import numpy as np
import pytest
import torch

from shaders.spec import PRESETS
from trainer.library import encoder_tuning
from trainer.library.encoder_tuning import TuningCache, choose, machine_key, measure_medians, pick
from trainer.library.miniconv import MiniConvEncoder, timed_batch

SHAPE = {"layer": "first_conv", "batch": 64, "input": [9, 85, 85]}


class Timer:
    """An injected measurement: fixed medians, and a count of the times it was asked."""

    def __init__(self, seconds: dict[str, float]) -> None:
        self.seconds, self.calls = seconds, 0

    def __call__(self, variants):
        self.calls += 1
        return {k: self.seconds[k] for k in variants}


def forms() -> dict:
    return {"one": lambda: None, "two": lambda: None}


@pytest.fixture
def cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "pinfactory"


def test_a_choice_is_measured_once_then_read_back_by_its_key(tmp_path):
    path = tmp_path / "c" / "tuning.json"
    timer = Timer({"one": 2.0, "two": 1.0})
    first = choose(SHAPE, forms(), cache=TuningCache(path), measure=timer)
    assert (first.name, first.source, timer.calls) == ("two", "measured", 1)
    again = choose(SHAPE, forms(), cache=TuningCache(path), measure=timer)  # a new process
    assert (again.name, again.source, again.seconds, timer.calls) == (
        "two", "cache", {"one": 2.0, "two": 1.0}, 1)
    # another shape, or the same one on another torch / thread count, is measured afresh
    choose({**SHAPE, "batch": 128}, forms(), cache=TuningCache(path), measure=timer)
    assert timer.calls == 2
    for change in ({"torch": "0.0.1"}, {"threads": machine_key()["threads"] + 1},
                   {"capability": "AVX2"}, {"cpu": "another CPU"}):
        other = {**machine_key(), **change}
        assert choose(SHAPE, forms(), cache=TuningCache(path), machine=other,
                      measure=Timer({"one": 1.0, "two": 3.0})).name == "one"
    assert choose(SHAPE, forms(), cache=TuningCache(path), measure=timer).source == "cache"
    entries = json.loads(path.read_text())["entries"]
    assert len(entries) == 6
    key = json.loads(next(iter(entries)))
    assert set(key) == {"cpu", "torch", "capability", "threads", "shape"}
    assert key["cpu"] == encoder_tuning.cpu_model()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert not list(path.parent.glob(".*tmp"))  # written atomically: no temporary left


@pytest.mark.parametrize("text", ["{not json", '{"schema": 99, "entries": {}}', "[1, 2]",
                                  '{"schema": 1, "entries": {"k": {"seconds": {}}}}',
                                  b"\xff\xfe"])
def test_a_corrupt_cache_is_ignored_with_one_line_and_rewritten(tmp_path, caplog, text):
    path = tmp_path / "tuning.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    timer = Timer({"one": 1.0, "two": 1.5})
    with caplog.at_level(logging.WARNING, logger="trainer.library.encoder_tuning"):
        assert choose(SHAPE, forms(), cache=TuningCache(path), measure=timer).name == "one"
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "ignored" in warnings[0].getMessage()
    assert "\n" not in warnings[0].getMessage()
    assert timer.calls == 1
    assert json.loads(path.read_text())["schema"] == encoder_tuning.SCHEMA  # rewritten
    caplog.clear()
    assert choose(SHAPE, forms(), cache=TuningCache(path), measure=timer).source == "cache"
    assert not caplog.records


def test_a_cached_choice_that_is_no_longer_offered_is_measured_again(tmp_path):
    path = tmp_path / "tuning.json"
    choose(SHAPE, forms(), cache=TuningCache(path), measure=Timer({"one": 2.0, "two": 1.0}))
    only_one = {"one": lambda: None, "three": lambda: None}
    timer = Timer({"one": 1.0, "three": 2.0})
    assert choose(SHAPE, only_one, cache=TuningCache(path), measure=timer).name == "one"
    assert timer.calls == 1


def test_medians_on_a_fixed_clock_and_the_plain_form_wins_a_near_tie():
    now = [0.0]
    cost = {"one": [5.0, 1.0, 1.0, 9.0, 1.0, 1.0], "two": [5.0, 2.0, 2.0, 2.0, 0.1, 2.0]}
    calls = {"one": 0, "two": 0}

    def variant(name):
        def run():
            now[0] += cost[name][calls[name]]
            calls[name] += 1
        return run

    seconds = measure_medians({k: variant(k) for k in cost}, budget_s=100.0,
                              clock=lambda: now[0])
    assert seconds == {"one": 1.0, "two": 2.0}  # the warmup call (5.0) is not counted
    assert calls == {"one": 6, "two": 6}  # 1 warmup + MAX_REPEATS
    calls.update(one=0, two=0)
    now[0] = 0.0
    measure_medians({k: variant(k) for k in cost}, budget_s=0.0, clock=lambda: now[0])
    assert calls == {"one": 4, "two": 4}  # over budget: 1 warmup + MIN_REPEATS
    assert pick({"one": 1.0, "two": 0.99}) == "one"
    assert pick({"one": 1.0, "two": 0.9}) == "two"


def test_the_timed_batch_is_the_batch_bucket_capped():
    per_sample = 42 * 42 * 8
    assert [timed_batch(b, per_sample) for b in (1, 3, 4, 64, 100, 128, 256)] == [
        1, 4, 4, 64, 128, 128, 128]
    assert timed_batch(256, 200 * 200 * 8) == 4  # 128 * 42 * 42 / (200 * 200) = 5.6
    assert timed_batch(8, 10**9) == 1


def _encoder_pair(preset: str, seed: int) -> list[MiniConvEncoder]:
    torch.manual_seed(seed)
    one = MiniConvEncoder(PRESETS[preset].with_input(48, 48), "one")
    for p in one.parameters():  # biases away from zero: every branch of the clamp is used
        if p.dim() == 1:
            torch.nn.init.uniform_(p, -0.3, 0.6)
    two = MiniConvEncoder(one.spec, "two")
    two.load_state_dict(one.state_dict())
    return [one, two]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_form_computes_the_same_stored_values_and_gradients(preset):
    encoders = _encoder_pair(preset, seed=1)
    assert [e.layers[0].phases for e in encoders] == [1, 2]
    obs = torch.randint(0, 256, (8, 9, 48, 48), dtype=torch.uint8,
                        generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        maps = [e.encode_uint8(obs) for e in encoders]
    assert torch.equal(maps[0], maps[1])  # bit-exact on byte inputs
    outs = [e(obs.float() / 255.0) for e in encoders]
    assert torch.equal(outs[0], outs[1])
    upstream = torch.randn(outs[0].shape, generator=torch.Generator().manual_seed(3))
    for out in outs:
        out.backward(upstream)
    for (name, p), q in zip(encoders[0].named_parameters(), encoders[1].parameters(),
                            strict=True):
        scale = p.grad.abs().max().item()
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-4 * scale, msg=name)


def test_auto_measures_at_first_use_per_batch_and_leaves_the_model_alone(cache_home):
    spec = PRESETS["miniconv-4"].with_input(24, 24)
    torch.manual_seed(0)
    auto = MiniConvEncoder(spec)  # "auto" is the default
    one = MiniConvEncoder(spec, "one")
    one.load_state_dict(auto.state_dict())
    first = auto.layers[0]
    assert first.phases is None and first.choice is None
    x = torch.rand(6, 9, 24, 24, generator=torch.Generator().manual_seed(1))
    rng = torch.get_rng_state()
    out = auto(x)
    assert torch.equal(torch.get_rng_state(), rng)  # measuring draws no global random number
    assert first.choice.source == "measured" and first.choice.key["shape"]["batch"] == 8
    assert first.phases == encoder_tuning.FIRST_CONV_FORMS[first.choice.name]
    assert all(p.grad is None for p in auto.parameters())
    assert torch.equal(out, one(x))
    entries = json.loads((cache_home / "encoder_tuning.json").read_text())["entries"]
    assert [json.loads(k)["shape"]["input"] for k in entries] == [[9, 25, 25]]
    # another encoder of the same shape in a new process reads the file, not the clock
    encoder_tuning._CACHES.clear()
    again = MiniConvEncoder(spec)
    again(x[:5])
    assert again.layers[0].choice.source == "cache"
    assert again.layers[0].choice.name == first.choice.name
    again(x[:2])  # another batch bucket: measured
    assert again.layers[0].choice.key["shape"]["batch"] == 2
    assert len(json.loads((cache_home / "encoder_tuning.json").read_text())["entries"]) == 2


def test_auto_measures_inside_inference_mode_with_the_bytes_dtype(cache_home):
    enc = MiniConvEncoder(PRESETS["miniconv-4"].with_input(16, 16))
    obs = torch.randint(0, 256, (3, 9, 16, 16), dtype=torch.uint8)
    with torch.inference_mode():
        got = enc.encode_uint8(obs)
    assert enc.layers[0].choice.key["shape"]["dtype"] == "uint8"
    fixed = MiniConvEncoder(enc.spec, "one")
    fixed.load_state_dict(enc.state_dict())
    assert torch.equal(got, fixed.encode_uint8(obs))


def test_an_odd_output_width_has_one_form_and_measures_nothing(cache_home):
    spec = PRESETS["miniconv-4"].with_input(20, 26)  # first conv output width 13
    enc = MiniConvEncoder(spec)
    enc(torch.rand(2, 9, 20, 26))
    assert enc.layers[0].phases == 1 and enc.layers[0].choice is None
    assert MiniConvEncoder(spec, "two").layers[0].phases == 1
    assert not cache_home.exists()


def test_a_bad_form_is_one_line_naming_field_value_and_choices():
    with pytest.raises(ValueError, match=r"^first_conv = 'three': must be one of auto, one, two$"):
        MiniConvEncoder(PRESETS["miniconv-4"], "three")


def test_the_train_config_forces_the_form(cache_home, tmp_path):
    from trainer.commands.train_config import config_from
    from trainer.library.extractor import MiniConvExtractor
    from trainer.library.training import TrainConfig, model_kwargs

    space = gym.spaces.Box(0, 255, (9, 84, 84), np.uint8)
    for form, phases in (("one", 1), ("two", 2)):
        cfg = TrainConfig(first_conv=form)
        cfg.validate()
        kw = model_kwargs(cfg, None)["policy_kwargs"]
        assert kw["features_extractor_kwargs"]["first_conv"] == form
        net = MiniConvExtractor(space, **kw["features_extractor_kwargs"])
        net(torch.rand(4, 9, 84, 84)).sum().backward()
        assert net.encoder.layers[0].phases == phases and net.encoder.layers[0].choice is None
    assert not cache_home.exists()  # nothing was measured
    # "auto" (the default) records no form in the run: each machine measures its own
    kw = model_kwargs(TrainConfig(), None)["policy_kwargs"]
    assert "first_conv" not in kw["features_extractor_kwargs"]
    with pytest.raises(ValueError, match=r"^first_conv = 'wide': must be one of auto, one, two$"):
        TrainConfig(first_conv="wide").validate()
    import argparse

    path = tmp_path / "train.toml"
    path.write_text('first_conv = "two"\n')
    args = argparse.Namespace(config=str(path), first_conv=None)
    assert config_from(TrainConfig, args).first_conv == "two"
    args.first_conv = "one"  # a flag given overrides the file
    assert config_from(TrainConfig, args).first_conv == "one"
    path.write_text('first_conv = "wide"\n')
    with pytest.raises(ValueError, match="first_conv") as exc:
        config_from(TrainConfig, argparse.Namespace(config=str(path), first_conv=None))
    assert "\n" not in str(exc.value)
