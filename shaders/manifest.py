"""The bundle manifest as typed, frozen values: what the compiler writes to `manifest.json` and
every executor reads.

`BundleManifest.from_dict` parses and checks the JSON object (every fault is one
:class:`ManifestError` line naming the field, the value and the limit) and
`BundleManifest.to_dict` gives back exactly that object, so the compiler builds a manifest from
these types and the on-disk format is the one `shaders.bundle` has always written. A key a
schema version does not have (``uniforms`` and ``rounding`` before 2, ``preprocess`` before 3;
``files`` and ``content_hash`` before `Bundle.create` adds them) is None here and absent there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NoReturn

from shaders.glsl import GLSL_VERSIONS, ROUNDINGS
from shaders.preprocess import Preprocess
from shaders.profiles import PROFILES
from shaders.spec import EncoderSpec

# 2: the manifest's `uniforms` must be set on every pass (an executor reading only 1 would
# leave them zero); 1 is still read, its passes need no uniforms.
# 3: the manifest's `preprocess` (filter, task crop window) must be applied (an executor
# reading only 2 would resize nearest, whole frame); 1 and 2 mean exactly that.
BUNDLE_SCHEMA_VERSION = 3
READABLE_SCHEMA_VERSIONS = (1, 2, 3)
GLES_MAJORS = (2, 3)
# No device profile allows a larger texture side.
MAX_TEXTURE_SIDE = max(p.max_texture_size for p in PROFILES.values())


class ManifestError(ValueError):
    """A manifest field that is missing, malformed or out of range; one line naming it."""


def _fail(field: str, value: Any, rule: str) -> NoReturn:
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    raise ManifestError(f"{field} = {shown}: {rule}")


def _object(value: Any, field: str, required: tuple[str, ...],
            optional: tuple[str, ...] = ()) -> dict[str, Any]:
    if not isinstance(value, dict):
        _fail(field, value, "must be an object")
    for key in required:
        if key not in value:
            raise ManifestError(f"{field}: missing key {key!r}")
    unknown = sorted(set(value) - set(required) - set(optional))
    if unknown:
        raise ManifestError(f"{field}: unknown key {unknown[0]!r}")
    return value


def _int(value: Any, field: str, lo: int, hi: int | None = None) -> int:
    if (not isinstance(value, int) or isinstance(value, bool) or value < lo
            or (hi is not None and value > hi)):
        _fail(field, value, f"must be an integer in {lo}..{hi}" if hi is not None
              else f"must be an integer >= {lo}")
    return value


def _str(value: Any, field: str, choices: tuple[str, ...] | None = None) -> str:
    if choices is not None:
        if value not in choices:
            _fail(field, value, f"must be one of {', '.join(repr(c) for c in choices)}")
    elif not isinstance(value, str) or not value:
        _fail(field, value, "must be a non-empty string")
    return value


def _positive(value: Any, field: str) -> float:
    if (not isinstance(value, (int, float)) or isinstance(value, bool)
            or not math.isfinite(value) or value <= 0):
        _fail(field, value, "must be a finite number > 0")
    return value


def _ints(value: Any, field: str, n: int, lo: int, hi: int | None = None) -> tuple[int, ...]:
    if not isinstance(value, list) or len(value) != n:
        _fail(field, value, f"must be a list of {n} integers")
    return tuple(_int(v, f"{field}[{i}]", lo, hi) for i, v in enumerate(value))


@dataclass(frozen=True)
class TextureSize:
    """One RGBA8 texture the executor allocates (a framebuffer target)."""

    width: int
    height: int

    @classmethod
    def from_dict(cls, d: Any, field: str) -> TextureSize:
        d = _object(d, field, ("width", "height"))
        return cls(_int(d["width"], f"{field}.width", 1, MAX_TEXTURE_SIDE),
                   _int(d["height"], f"{field}.height", 1, MAX_TEXTURE_SIDE))

    def to_dict(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height}


@dataclass(frozen=True)
class PassEntry:
    """One fragment pass: its shader file, input textures, output texture and viewport.

    `layer` is None for the preprocess pass (the first); `quant_scale` is written for layer
    passes only. `samples`, `textures` and `macs` are the cost model's figures.
    """

    name: str
    shader: str
    layer: int | None
    inputs: tuple[str, ...]
    output: str
    viewport: tuple[int, int, int, int]
    samples: int
    textures: int
    macs: int
    quant_scale: float | None = None

    @classmethod
    def from_dict(cls, d: Any, field: str, layers: int) -> PassEntry:
        d = _object(d, field, ("name", "shader", "layer", "inputs", "output", "viewport",
                               "samples", "textures", "macs"), ("quant_scale",))
        layer = d["layer"]
        if layer is not None:
            _int(layer, f"{field}.layer", 0, layers - 1)
        inputs = d["inputs"]
        if not isinstance(inputs, list) or not inputs:
            _fail(f"{field}.inputs", inputs, "must be a non-empty list of texture names")
        x, y, w, h = _ints(d["viewport"], f"{field}.viewport", 4, 0, MAX_TEXTURE_SIDE)
        if w < 1 or h < 1:
            _fail(f"{field}.viewport", d["viewport"], "width and height must be >= 1")
        quant = d.get("quant_scale")
        return cls(
            _str(d["name"], f"{field}.name"), _str(d["shader"], f"{field}.shader"), layer,
            tuple(_str(v, f"{field}.inputs[{i}]") for i, v in enumerate(inputs)),
            _str(d["output"], f"{field}.output"), (x, y, w, h),
            _int(d["samples"], f"{field}.samples", 0), _int(d["textures"], f"{field}.textures", 0),
            _int(d["macs"], f"{field}.macs", 0),
            None if quant is None else _positive(quant, f"{field}.quant_scale"))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name, "shader": self.shader, "layer": self.layer,
            "inputs": list(self.inputs), "output": self.output, "viewport": list(self.viewport),
            "samples": self.samples, "textures": self.textures, "macs": self.macs,
        }
        if self.quant_scale is not None:
            d["quant_scale"] = self.quant_scale
        return d


@dataclass(frozen=True)
class InputGeometry:
    """The encoder input the bundle was compiled for (the encoder spec's own figures)."""

    height: int
    width: int
    frame_stack: int
    channels_per_frame: int
    frame_format: str
    preprocess: str  # a description for people; the `preprocess` entry is what executors read

    @classmethod
    def from_dict(cls, d: Any, encoder: EncoderSpec) -> InputGeometry:
        d = _object(d, "input", ("height", "width", "frame_stack", "channels_per_frame",
                                 "frame_format", "preprocess"))
        for key in ("height", "width", "frame_stack", "channels_per_frame"):
            if d[key] != getattr(encoder, key):
                _fail(f"input.{key}", d[key], f"must equal encoder.{key} "
                                              f"{getattr(encoder, key)}")
        return cls(d["height"], d["width"], d["frame_stack"], d["channels_per_frame"],
                   _str(d["frame_format"], "input.frame_format", ("RGBA8",)),
                   _str(d["preprocess"], "input.preprocess"))

    def to_dict(self) -> dict[str, Any]:
        return {"height": self.height, "width": self.width, "frame_stack": self.frame_stack,
                "channels_per_frame": self.channels_per_frame,
                "frame_format": self.frame_format, "preprocess": self.preprocess}


@dataclass(frozen=True)
class PreprocessEntry:
    """The bundle's filter and task crop, and the taps per axis its pass was compiled for."""

    config: Preprocess
    taps: tuple[int, int] | None = None

    @classmethod
    def from_dict(cls, d: Any) -> PreprocessEntry:
        if not isinstance(d, dict):
            _fail("preprocess", d, "must be an object")
        try:
            config = Preprocess.from_dict(d)
        except ValueError as exc:
            raise ManifestError(str(exc)) from None
        taps = d.get("taps")
        return cls(config, None if taps is None else _ints(taps, "preprocess.taps", 2, 1))

    @property
    def config_and_taps(self) -> tuple[Preprocess, tuple[int, int]]:
        """The filter and crop, and the taps per axis (one when the entry names none)."""
        return self.config, self.taps or (1, 1)

    def to_dict(self) -> dict[str, Any]:
        d = self.config.to_dict()
        if self.taps is not None:
            d["taps"] = list(self.taps)
        return d


@dataclass(frozen=True)
class OutputLayout:
    """The feature map read back from the atlas texture: K x H' x W' bytes."""

    texture: str
    shape: tuple[int, int, int]
    dtype: str
    bytes: int
    scale: float
    layout: str

    @classmethod
    def from_dict(cls, d: Any, encoder: EncoderSpec) -> OutputLayout:
        d = _object(d, "output", ("texture", "shape", "dtype", "bytes", "scale", "layout"))
        shape = _ints(d["shape"], "output.shape", 3, 1)
        if shape != encoder.output_shape:
            _fail("output.shape", d["shape"], f"must equal the encoder's output shape "
                                              f"{list(encoder.output_shape)}")
        k, h, w = shape
        if d["bytes"] != k * h * w:
            _fail("output.bytes", d["bytes"], f"must be K * H' * W' = {k * h * w}")
        return cls(_str(d["texture"], "output.texture"), (k, h, w),
                   _str(d["dtype"], "output.dtype", ("uint8",)), d["bytes"],
                   _positive(d["scale"], "output.scale"), _str(d["layout"], "output.layout"))

    def to_dict(self) -> dict[str, Any]:
        return {"texture": self.texture, "shape": list(self.shape), "dtype": self.dtype,
                "bytes": self.bytes, "scale": self.scale, "layout": self.layout}


_REQUIRED = ("schema_version", "profile", "glsl_version", "gles_major", "encoder", "input",
             "textures", "passes", "output")
_OPTIONAL = ("preprocess", "rounding", "uniforms", "vertex_shader", "weights", "files",
             "content_hash")


@dataclass(frozen=True)
class BundleManifest:
    """A bundle's `manifest.json`. `textures`, `uniforms` and `files` are read-only mappings."""

    schema_version: int
    profile: str
    glsl_version: str
    gles_major: int
    encoder: EncoderSpec
    input: InputGeometry
    textures: Mapping[str, TextureSize]
    passes: tuple[PassEntry, ...]
    output: OutputLayout
    preprocess: PreprocessEntry | None = None  # schema 3
    rounding: str | None = None  # schema 2
    uniforms: Mapping[str, float] | None = None  # schema 2: set on every pass declaring them
    vertex_shader: str | None = None
    weights: str | None = None  # the CPU fallback's weights file
    files: Mapping[str, str] | None = None  # name -> sha256, set by `Bundle.create`
    content_hash: str | None = None  # set by `Bundle.create`

    @property
    def preprocess_config(self) -> tuple[Preprocess, tuple[int, int]]:
        """The filter and task crop, and the taps per axis of the preprocess pass; a bundle
        without a `preprocess` entry (schema 1, 2) is nearest, whole frame, one tap."""
        return (self.preprocess or PreprocessEntry(Preprocess())).config_and_taps

    @classmethod
    def from_dict(cls, d: Any) -> BundleManifest:
        """Parse and check a manifest object; every fault is one ManifestError line."""
        # The version first: a newer schema's keys are unknown here.
        version = d.get("schema_version") if isinstance(d, dict) else None
        if isinstance(d, dict) and (version not in READABLE_SCHEMA_VERSIONS
                                    or isinstance(version, bool)):
            _fail("schema_version", version, "this version reads "
                  + ", ".join(str(v) for v in READABLE_SCHEMA_VERSIONS))
        d = _object(d, "manifest", _REQUIRED, _OPTIONAL)
        try:
            encoder = EncoderSpec.from_dict(d["encoder"])
        except ValueError as exc:
            raise ManifestError(f"encoder: {exc}") from None
        textures = d["textures"]
        if not isinstance(textures, dict) or not textures:
            _fail("textures", textures, "must be a non-empty object of name -> size")
        passes = d["passes"]
        if not isinstance(passes, list) or not passes:
            _fail("passes", passes, "must be a non-empty list, the preprocess pass first")
        parsed = tuple(PassEntry.from_dict(p, f"passes[{i}]", len(encoder.layers))
                       for i, p in enumerate(passes))
        if parsed[0].layer is not None:
            _fail("passes[0].layer", parsed[0].layer, "must be null (the preprocess pass)")
        uniforms = d.get("uniforms")
        if uniforms is not None:
            if not isinstance(uniforms, dict):
                _fail("uniforms", uniforms, "must be an object of name -> number")
            for name, value in uniforms.items():
                if (not isinstance(value, (int, float)) or isinstance(value, bool)
                        or not math.isfinite(value)):
                    _fail(f"uniforms[{name!r}]", value, "must be a finite number")
        files = d.get("files")
        if files is not None and not isinstance(files, dict):
            _fail("files", files, "must be an object of name -> sha256")
        optional_str = {k: None if d.get(k) is None else _str(d[k], k)
                        for k in ("vertex_shader", "weights", "content_hash")}
        optional_str["rounding"] = (None if d.get("rounding") is None
                                    else _str(d["rounding"], "rounding", ROUNDINGS))
        return cls(
            version, _str(d["profile"], "profile"),
            _str(d["glsl_version"], "glsl_version", GLSL_VERSIONS),
            _int(d["gles_major"], "gles_major", min(GLES_MAJORS), max(GLES_MAJORS)),
            encoder, InputGeometry.from_dict(d["input"], encoder),
            MappingProxyType({name: TextureSize.from_dict(size, f"textures[{name!r}]")
                              for name, size in textures.items()}),
            parsed, OutputLayout.from_dict(d["output"], encoder),
            None if "preprocess" not in d else PreprocessEntry.from_dict(d["preprocess"]),
            optional_str["rounding"],
            None if uniforms is None else MappingProxyType(dict(uniforms)),
            optional_str["vertex_shader"], optional_str["weights"],
            None if files is None else MappingProxyType(dict(files)),
            optional_str["content_hash"])

    def to_dict(self) -> dict[str, Any]:
        """The JSON object this manifest is (the exact one `from_dict` read)."""
        d: dict[str, Any] = {
            "schema_version": self.schema_version, "profile": self.profile,
            "glsl_version": self.glsl_version, "gles_major": self.gles_major,
            "encoder": self.encoder.to_dict(), "input": self.input.to_dict(),
        }
        if self.preprocess is not None:
            d["preprocess"] = self.preprocess.to_dict()
        if self.rounding is not None:
            d["rounding"] = self.rounding
        if self.uniforms is not None:
            d["uniforms"] = dict(self.uniforms)
        for key in ("vertex_shader", "weights"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key)
        d["textures"] = {name: size.to_dict() for name, size in self.textures.items()}
        d["passes"] = [p.to_dict() for p in self.passes]
        d["output"] = self.output.to_dict()
        if self.files is not None:
            d["files"] = dict(self.files)
        if self.content_hash is not None:
            d["content_hash"] = self.content_hash
        return d
