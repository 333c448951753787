"""The compiler's bundle: deterministic bytes, verified hashes, refusals, cost model."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shaders.bundle import Bundle
from shaders.compiler import compile_encoder
from shaders.cost import frame_cost
from shaders.glsl import float_literal
from shaders.spec import PRESETS, ConvLayer, EncoderSpec
from shaders.weights import random_weights


def bundle_for(preset="miniconv-16", profile="pi-zero-2w", seed=0):
    spec = PRESETS[preset]
    return compile_encoder(spec, random_weights(spec, np.random.default_rng(seed)), profile)


def test_same_inputs_give_the_same_bytes(tmp_path):
    a, b = bundle_for().write(tmp_path / "a"), bundle_for().write(tmp_path / "b")
    for f in sorted(a.iterdir()):
        assert f.read_bytes() == (b / f.name).read_bytes(), f.name
    assert bundle_for(seed=1).manifest["content_hash"] != bundle_for().manifest["content_hash"]


def test_manifest_lists_every_pass_in_order_with_its_figures():
    m = bundle_for().manifest
    names = [p["name"] for p in m["passes"]]
    assert names[0] == "preprocess" and len(names) == 1 + 2 + 4 + 4
    assert m["output"] == {**m["output"], "shape": [16, 11, 11], "bytes": 1936}
    assert m["textures"]["features"] == {"width": 44, "height": 11}
    assert all(p["samples"] <= 64 and p["textures"] <= 8 for p in m["passes"])
    assert m["glsl_version"] == "100" and m["input"]["frame_stack"] == 3


def test_glsl_dialects_and_explicit_precision():
    es2, es3 = bundle_for(profile="pi-zero-2w"), bundle_for(profile="jetson-nano")
    for name, data in es2.files.items():
        if name.endswith(".glsl"):
            text = data.decode()
            assert text.startswith("#version 100\nprecision highp float;")
            assert "texture2D(" in text or name == "vertex.glsl"
    frag = es3.text("layer0_conv_out0.glsl")
    assert frag.startswith("#version 300 es") and "out vec4 fragColor;" in frag


@settings(max_examples=300)
@given(st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_weight_literals_round_trip_to_the_same_float32(value):
    text = float_literal(value)
    assert "." in text
    assert np.float32(text) == np.float32(value)


def test_compiler_refuses_specs_over_the_pi_budget():
    spec = EncoderSpec("big", 84, 84, 3, (ConvLayer(8, kernel=5, stride=2),))
    weights = random_weights(spec, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"layers\[0\].*75 texture samples.*limit of 64"):
        compile_encoder(spec, weights, "pi-zero-2w")
    compile_encoder(spec, weights, "llvmpipe")  # the CI profile has the budget for it


@pytest.mark.parametrize("tamper, message", [
    (lambda d: (d / "layer1_conv_out0.glsl").write_text("void main() {}"),
     r"layer1_conv_out0.glsl: sha256 does not match"),
    (lambda d: (d / "vertex.glsl").unlink(), r"vertex.glsl: listed in the manifest but missing"),
    (lambda d: _edit_manifest(d, schema_version=99), r"schema_version 99 is unknown"),
    (lambda d: _edit_manifest(d, profile="llvmpipe"), r"content_hash does not match"),
])
def test_tampered_bundles_are_refused_naming_the_file(tmp_path, tamper, message):
    d = bundle_for().write(tmp_path / "b")
    Bundle.load(d)
    tamper(d)
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        Bundle.load(d)


def _edit_manifest(d, **changes):
    path = d / "manifest.json"
    m = json.loads(path.read_text())
    m.update(changes)
    path.write_text(json.dumps(m))


def test_cost_model_counts_the_passes():
    cost = frame_cost(bundle_for("miniconv-4"), frame_size=(400, 400))
    spec = PRESETS["miniconv-4"]
    assert cost.macs == spec.macs
    assert len(cost.passes) == 6
    assert cost.feature_bytes == 484 and cost.raw_frame_bytes == 400 * 400 * 4
    first = cost.passes[1]
    assert first.texels == 42 * 42 and first.bytes_read == 42 * 42 * 27 * 4
    report = cost.report()
    assert "670 M MAC/s" in report and "layer0_conv_out0" in report and "11.9 ns" in report
    # 84x84 preprocess (1 sample), 2 x 42x42 x 27, 2 x 21x21 x 18, 11x11 x 18 texel samples.
    samples = 84 * 84 + 2 * 42 * 42 * 27 + 2 * 21 * 21 * 18 + 11 * 11 * 18
    assert cost.texel_samples == samples
    assert cost.sample_seconds == pytest.approx(8 / 670e6)
    assert cost.predicted_seconds == pytest.approx(
        spec.macs / 670e6 + samples * 8 / 670e6 + 6 * 0.5e-3)


@pytest.mark.parametrize("profile", ["pi-zero-2w", "jetson-nano", "llvmpipe"])
def test_every_sampling_pass_reads_the_byte_scale_from_the_manifest_uniform(profile):
    bundle = bundle_for(profile=profile)
    m = bundle.manifest
    assert m["schema_version"] == 3 and m["rounding"] == "uniform-scale"
    assert m["uniforms"] == {"u_byte_scale": 255.0}
    for p in m["passes"]:
        text = bundle.text(p["shader"])
        helper = text[text.index("vec4 texel_bytes("):]
        helper = helper[:helper.index("}")]
        assert "uniform float u_byte_scale;" in text, p["name"]
        assert "* u_byte_scale + 0.5)" in helper and "255.0" not in helper, p["name"]
    # The budgets are the same as before: one sample per tap and texture.
    assert all(p["samples"] <= 64 and p["textures"] <= 8
               for p in bundle_for(profile="pi-zero-2w").manifest["passes"])


def test_the_constant_scale_formulation_is_still_available():
    spec = PRESETS["miniconv-4"]
    b = compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), "pi-zero-2w",
                        rounding="constant-scale")
    assert b.manifest["uniforms"] == {} and b.manifest["rounding"] == "constant-scale"
    assert "floor(texture2D(s, uv) * 255.0 + 0.5)" in b.text("layer0_conv_out0.glsl")
    assert "u_byte_scale" not in b.text("layer0_conv_out0.glsl")


def test_an_unknown_rounding_is_refused_naming_the_choices():
    spec = PRESETS["miniconv-4"]
    weights = random_weights(spec, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"rounding = 'fast': must be one of uniform-scale, "
                                         r"constant-scale"):
        compile_encoder(spec, weights, "llvmpipe", rounding="fast")


def test_schema_1_bundles_still_load(tmp_path):
    old = bundle_for()
    manifest = {k: v for k, v in old.manifest.items()
                if k not in ("files", "content_hash", "rounding", "uniforms")}
    manifest["schema_version"] = 1
    d = Bundle.create(manifest, old.files).write(tmp_path / "v1")
    assert Bundle.load(d).manifest["schema_version"] == 1
