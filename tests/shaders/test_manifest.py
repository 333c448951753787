"""The typed bundle manifest (`shaders.manifest`, issue 28): the compiler writes it, every
executor reads it, and it is exactly the JSON `manifest.json` has always held."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shaders.bundle import MANIFEST, Bundle, BundleError, content_hash
from shaders.compiler import compile_encoder
from shaders.manifest import BundleManifest, ManifestError, PassEntry
from shaders.preprocess import CropWindow, Preprocess
from shaders.spec import PRESETS
from shaders.weights import random_weights

SPEC = PRESETS["miniconv-4"]


@pytest.fixture(scope="module")
def compiled() -> Bundle:
    pre = Preprocess("area", CropWindow(0, 100, 600, 250), (400, 600))
    return compile_encoder(SPEC, random_weights(SPEC, np.random.default_rng(0)), "llvmpipe",
                           preprocess=pre)


@pytest.mark.parametrize("profile, rounding", [("llvmpipe", "uniform-scale"),
                                               ("pi-zero-2w", "constant-scale"),
                                               ("jetson-nano", "uniform-scale")])
def test_a_compiled_manifest_round_trips_byte_for_byte(tmp_path, profile, rounding):
    spec = PRESETS["miniconv-16"]
    bundle = compile_encoder(spec, random_weights(spec, np.random.default_rng(1)), profile,
                             rounding=rounding)
    d = bundle.write(tmp_path / "b")
    on_disk = (d / MANIFEST).read_text()
    typed = Bundle.load(d).parsed_manifest()
    assert json.dumps(typed.to_dict(), indent=2, sort_keys=True) + "\n" == on_disk
    assert typed.to_dict() == bundle.manifest
    assert BundleManifest.from_dict(typed.to_dict()) == typed
    assert typed.encoder == spec and typed.profile == profile
    assert [p.layer for p in typed.passes][:2] == [None, 0]
    assert typed.passes[0].quant_scale is None and typed.passes[1].quant_scale == 1.0 / 255.0


def test_the_preprocess_entry_and_older_schemas_round_trip(compiled):
    typed = compiled.parsed_manifest()
    assert typed.to_dict() == compiled.manifest
    pre, taps = typed.preprocess_config
    assert pre.filter == "area" and pre.crop == CropWindow(0, 100, 600, 250)
    assert taps == tuple(compiled.manifest["preprocess"]["taps"])
    for version, dropped in ((1, ("rounding", "uniforms", "preprocess")), (2, ("preprocess",))):
        old = {k: v for k, v in compiled.manifest.items() if k not in dropped}
        old["schema_version"] = version
        typed = BundleManifest.from_dict(old)
        assert typed.to_dict() == old
        assert typed.preprocess_config == (Preprocess(), (1, 1))


def _edited(manifest: dict, path: tuple, value: object) -> dict:
    m = json.loads(json.dumps(manifest))
    target = m
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return m


@pytest.mark.parametrize("path, value, match", [
    (("gles_major",), 4, r"^gles_major = 4: must be an integer in 2\.\.3$"),
    (("glsl_version",), "330", r"^glsl_version = '330': must be one of '100', '300 es'$"),
    (("passes", 1, "viewport"), [0, 0, 0, 21],
     r"^passes\[1\]\.viewport = \[0, 0, 0, 21\]: width and height must be >= 1$"),
    (("passes", 2, "layer"), 9, r"^passes\[2\]\.layer = 9: must be an integer in 0\.\.2$"),
    (("textures", "stack0", "width"), 99999,
     r"^textures\['stack0'\]\.width = 99999: must be an integer in 1\.\.16384$"),
    (("output", "bytes"), 7, r"^output\.bytes = 7: must be K \* H' \* W' = \d+$"),
    (("input", "frame_stack"), 2, r"^input\.frame_stack = 2: must equal encoder\.frame_stack 3$"),
    (("preprocess", "taps"), [0, 8], r"^preprocess\.taps\[0\] = 0: must be an integer >= 1$"),
    (("uniforms", "u_byte_scale"), "255", r"^uniforms\['u_byte_scale'\] = '255': must be a "),
    (("padding",), "x", r"^manifest: unknown key 'padding'$"),
])
def test_a_bad_field_is_one_line_naming_field_value_and_limit(compiled, path, value, match):
    with pytest.raises(ManifestError, match=match) as err:
        BundleManifest.from_dict(_edited(compiled.manifest, path, value))
    assert "\n" not in str(err.value) and len(str(err.value)) < 200


def test_bundle_load_refuses_a_bad_field_naming_the_file(tmp_path, compiled):
    d = compiled.write(tmp_path / "b")
    manifest = _edited(compiled.manifest, ("passes", 1, "samples"), -1)
    manifest["content_hash"] = content_hash(manifest)
    (d / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"manifest\.json: passes\[1\]\.samples = -1: must be "
                                          r"an integer >= 0$") as err:
        Bundle.load(d)
    assert "\n" not in str(err.value)


def test_the_types_are_frozen(compiled):
    typed = compiled.parsed_manifest()
    with pytest.raises(AttributeError):
        typed.profile = "pi-zero-2w"  # type: ignore[misc]
    with pytest.raises(TypeError):
        typed.textures["stack0"] = typed.textures["features"]  # type: ignore[index]
    assert isinstance(typed.passes[0], PassEntry) and isinstance(typed.passes, tuple)
