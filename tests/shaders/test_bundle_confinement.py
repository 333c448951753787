"""A bundle and a run directory are data confined to their directory (issue 27, finding 6).

Each test builds the bundle an attacker would hand over, with a manifest whose hashes match,
so the old loader, which checked hashes only, loaded it: a shader that is a symbolic link to
``/etc/passwd``, an unlisted file, an oversize shader; and the malformed manifests that used
to escape as a raw IsADirectoryError or KeyError. Each is refused in one line.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from shaders.bundle import MANIFEST, Bundle, content_hash
from shaders.compiler import compile_encoder
from shaders.encoder_file import EncoderFile
from shaders.spec import PRESETS
from shaders.weights import random_weights

PASSWD = Path("/etc/passwd")


@pytest.fixture(scope="module")
def compiled() -> Bundle:
    spec = PRESETS["miniconv-4"]
    return compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), "pi-zero-2w")


def _refused(directory: Path, match: str) -> str:
    with pytest.raises(ValueError, match=match) as err:
        Bundle.load(directory)
    message = str(err.value)
    assert "\n" not in message and len(message) < 400, message
    return message


def _write_manifest(d: Path, manifest: object) -> None:
    (d / MANIFEST).write_text(json.dumps(manifest))


def test_the_compiled_bundle_loads(tmp_path, compiled):
    loaded = Bundle.load(compiled.write(tmp_path / "b"))
    assert loaded.manifest == compiled.manifest and loaded.files == compiled.files


def test_a_shader_that_links_to_etc_passwd_is_refused(tmp_path, compiled):
    # the manifest lists evil.glsl with /etc/passwd's own hash, so only confinement stops it
    files = {**compiled.files, "evil.glsl": PASSWD.read_bytes()}
    d = Bundle.create(compiled.manifest, files).write(tmp_path / "b")
    (d / "evil.glsl").unlink()
    (d / "evil.glsl").symlink_to(PASSWD)
    message = _refused(d, r"evil\.glsl: .*link to /etc/passwd, outside the bundle directory")
    assert str(d) in message
    # a relative link out of the directory is the same link
    (d / "evil.glsl").unlink()
    (d / "evil.glsl").symlink_to(os.path.relpath(PASSWD, d))
    _refused(d, r"evil\.glsl: .*outside the bundle directory")


def test_a_manifest_that_links_out_is_refused(tmp_path, compiled):
    d = compiled.write(tmp_path / "b")
    elsewhere = tmp_path / "elsewhere.json"
    (d / MANIFEST).rename(elsewhere)
    (d / MANIFEST).symlink_to(elsewhere)
    _refused(d, r"manifest\.json: the manifest is a link to .*outside the bundle directory")


def test_a_link_inside_the_bundle_is_read(tmp_path, compiled):
    d = compiled.write(tmp_path / "b")
    (d / "vertex.glsl").rename(d / "vertex.real")
    manifest = dict(compiled.manifest)
    manifest["files"] = {**manifest["files"], "vertex.real": manifest["files"]["vertex.glsl"]}
    manifest["content_hash"] = content_hash(manifest)
    _write_manifest(d, manifest)
    (d / "vertex.glsl").symlink_to("vertex.real")
    assert Bundle.load(d).files["vertex.glsl"] == compiled.files["vertex.glsl"]


def test_an_unlisted_file_is_refused(tmp_path, compiled):
    d = compiled.write(tmp_path / "b")
    (d / "extra.glsl").write_text("void main() {}\n")
    _refused(d, r"extra\.glsl: not listed in the manifest's files")
    (d / "extra.glsl").unlink()
    (d / "sub").mkdir()
    _refused(d, r"sub: not listed")


def test_an_oversize_shader_is_refused_naming_the_limit(tmp_path, compiled):
    from shaders.bundle import shader_limit

    limit = shader_limit("pi-zero-2w")
    big = b"// " + b"x" * limit + b"\nvoid main() {}\n"
    files = {**compiled.files, "layer0_conv_out0.glsl": big}
    d = Bundle.create(compiled.manifest, files).write(tmp_path / "b")
    _refused(d, rf"layer0_conv_out0\.glsl: .*{len(big)} bytes, over the limit of {limit} bytes")
    assert shader_limit("llvmpipe") > limit  # a profile with more samples allows more text


def test_an_oversize_manifest_is_refused(tmp_path, compiled):
    from shaders.bundle import MAX_MANIFEST_BYTES

    d = compiled.write(tmp_path / "b")
    manifest = dict(compiled.manifest, padding="x" * MAX_MANIFEST_BYTES)
    manifest["content_hash"] = content_hash(manifest)
    _write_manifest(d, manifest)
    _refused(d, rf"manifest\.json: the manifest is \d+ bytes, over the limit of "
                rf"{MAX_MANIFEST_BYTES}")


def test_a_directory_named_manifest_json_is_one_line(tmp_path):
    d = tmp_path / "b"
    (d / MANIFEST).mkdir(parents=True)
    _refused(d, r"manifest\.json: the manifest is a directory")


def _resigned(manifest: dict) -> dict:
    return {**manifest, "content_hash": content_hash(manifest)}


@pytest.mark.parametrize("edit, match", [
    (lambda m: _resigned({k: v for k, v in m.items() if k != "files"}), r"missing key 'files'"),
    (lambda m: _resigned({k: v for k, v in m.items() if k != "passes"}),
     r"missing key 'passes'"),
    (lambda m: {k: v for k, v in m.items() if k != "content_hash"},
     r"missing key 'content_hash'"),
    (lambda m: [m], r"must be a JSON object, not list"),
    (lambda m: _resigned({**m, "files": ["vertex.glsl"]}), r"files must be a non-empty object"),
    (lambda m: _resigned({**m, "files": {**m["files"], "vertex.glsl": 7}}),
     r"files\['vertex.glsl'\] must be a sha256"),
    (lambda m: _resigned({**m, "files": {**m["files"], "../up.glsl": "0" * 64}}),
     r"file name '\.\./up\.glsl' must be a plain name"),
    (lambda m: _resigned({**m, "passes": [{"name": "p"}]}),
     r"passes\[0\]\.shader None is not a listed file"),
    (lambda m: _resigned({**m, "vertex_shader": "nope.glsl"}),
     r"vertex_shader 'nope\.glsl' is not a listed file"),
])
def test_a_malformed_manifest_is_one_line_naming_the_field(tmp_path, compiled, edit, match):
    d = compiled.write(tmp_path / "b")
    _write_manifest(d, edit(json.loads(json.dumps(compiled.manifest))))
    _refused(d, match)


def test_a_manifest_that_is_not_utf8_is_one_line(tmp_path, compiled):
    d = compiled.write(tmp_path / "b")
    (d / MANIFEST).write_bytes(b"\xff\xfe{}")
    _refused(d, r"manifest\.json: not UTF-8")


def test_a_missing_bundle_is_one_line(tmp_path):
    _refused(tmp_path / "nope", r"bundle manifest not found")


# --- a run directory's encoder.json ---------------------------------------------------------


@pytest.fixture
def run_dir(tmp_path) -> Path:
    spec = PRESETS["miniconv-4"]
    run = tmp_path / "run"
    EncoderFile(spec, random_weights(spec, np.random.default_rng(0))).save(run)
    return run


def _edit_encoder_json(run: Path, **changes: object) -> None:
    path = run / "encoder.json"
    manifest = json.loads(path.read_text())
    manifest.update(changes)
    path.write_text(json.dumps(manifest))


def test_encoder_json_entries_are_confined_to_the_run_directory(tmp_path, run_dir):
    EncoderFile.load(run_dir)
    outside = tmp_path / "outside.safetensors"
    outside.write_bytes((run_dir / "encoder.safetensors").read_bytes())
    digest = hashlib.sha256(outside.read_bytes()).hexdigest()
    _edit_encoder_json(run_dir, weights={"file": str(outside), "sha256": digest})
    with pytest.raises(ValueError, match=r"weights\.file '/.*' must be a plain file name"):
        EncoderFile.load(run_dir)
    _edit_encoder_json(run_dir, weights={"file": "../outside.safetensors", "sha256": digest})
    with pytest.raises(ValueError, match=r"must be a plain file name in the run directory"):
        EncoderFile.load(run_dir)
    (run_dir / "encoder.safetensors").unlink()
    (run_dir / "encoder.safetensors").symlink_to(outside)
    _edit_encoder_json(run_dir, weights={"file": "encoder.safetensors", "sha256": digest})
    with pytest.raises(ValueError, match=r"resolves to .*outside\.safetensors, outside the run"):
        EncoderFile.load(run_dir)


@pytest.mark.parametrize("changes, match", [
    ({"weights": "encoder.safetensors"}, r"weights must be an object"),
    ({"spec": None}, r"spec is malformed"),
])
def test_a_malformed_encoder_json_is_one_line(run_dir, changes, match):
    _edit_encoder_json(run_dir, **changes)
    with pytest.raises(ValueError, match=match) as err:
        EncoderFile.load(run_dir)
    assert "\n" not in str(err.value)


def test_an_encoder_json_without_weights_is_one_line(run_dir):
    path = run_dir / "encoder.json"
    manifest = json.loads(path.read_text())
    del manifest["weights"]
    path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"encoder\.json: missing key 'weights'"):
        EncoderFile.load(run_dir)
