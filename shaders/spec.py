"""MiniConv layer specs: the one description of an encoder that torch, numpy and GLSL share.

An encoder reads `frame_stack` RGB frames, each padded to one RGBA texture (the alpha channel is
zero), so its input has ``4 * frame_stack`` channels in groups of four. Every layer writes its
output as RGBA8 textures, four channels per texture, and stores each value exactly as such a
texture does: clamped to [0, 1] and rounded to a multiple of 1/255.

Layer semantics (identical in `trainer.library.miniconv`, `shaders.reference` and the GLSL passes):

* ``conv``: ``y = bias + sum(w * x)`` over a k x k window (zero padding outside the input), then
  ``z = scale * y`` for ``relu`` or ``z = 0.5 + scale * y`` for ``clamp`` (a signed activation
  centred on mid-grey), then ``stored = floor(clamp(z, 0, 1) * 255 + 0.5) / 255``.
* ``pool``: over a k x k window with stride k on stored bytes; ``max`` keeps the largest byte,
  ``avg`` gives ``floor((sum + n // 2) / n)`` for n taps (integer arithmetic, so every executor
  agrees exactly).

'same' padding gives ``ceil(H / stride)`` outputs with ``pad_total = max((out - 1) * stride + k - H,
0)`` and ``pad_before = pad_total // 2``; 'valid' gives ``(H - k) // stride + 1``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from shaders.profiles import DeviceProfile

SPEC_SCHEMA_VERSION = 1
MAX_KERNEL = 5
CHANNELS_PER_TEXTURE = 4

Activation = Literal["relu", "clamp"]
Padding = Literal["valid", "same"]
PoolMode = Literal["max", "avg"]


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@dataclass(frozen=True)
class ConvLayer:
    """A k x k convolution writing `out_channels` (a multiple of 4) RGBA8 channels."""

    out_channels: int
    kernel: int
    stride: int = 1
    padding: Padding = "same"
    activation: Activation = "relu"
    scale: float = 1.0
    type: Literal["conv"] = "conv"

    def validate(self, index: int) -> None:
        where = f"layers[{index}]"
        _require(
            isinstance(self.out_channels, int) and self.out_channels > 0
            and self.out_channels % CHANNELS_PER_TEXTURE == 0,
            f"{where}.out_channels = {self.out_channels!r}: must be a positive multiple of 4",
        )
        _require(
            isinstance(self.kernel, int) and 1 <= self.kernel <= MAX_KERNEL,
            f"{where}.kernel = {self.kernel!r}: must be an integer in 1..{MAX_KERNEL}",
        )
        _require(self.stride in (1, 2), f"{where}.stride = {self.stride!r}: must be 1 or 2")
        _require(
            self.padding in ("valid", "same"),
            f"{where}.padding = {self.padding!r}: must be 'valid' or 'same'",
        )
        _require(
            self.activation in ("relu", "clamp"),
            f"{where}.activation = {self.activation!r}: must be 'relu' or 'clamp'",
        )
        _require(
            isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0,
            f"{where}.scale = {self.scale!r}: must be a finite number > 0",
        )

    def output_size(self, size: int) -> int:
        if self.padding == "same":
            return -(-size // self.stride)
        return (size - self.kernel) // self.stride + 1

    def pad_before(self, size: int) -> int:
        if self.padding == "valid":
            return 0
        out = self.output_size(size)
        return max((out - 1) * self.stride + self.kernel - size, 0) // 2


@dataclass(frozen=True)
class PoolLayer:
    """A k x k pooling with stride k over each RGBA8 texture."""

    mode: PoolMode = "max"
    kernel: int = 2
    type: Literal["pool"] = "pool"

    def validate(self, index: int) -> None:
        where = f"layers[{index}]"
        _require(self.mode in ("max", "avg"),
                 f"{where}.mode = {self.mode!r}: must be 'max' or 'avg'")
        _require(
            isinstance(self.kernel, int) and 2 <= self.kernel <= MAX_KERNEL,
            f"{where}.kernel = {self.kernel!r}: must be an integer in 2..{MAX_KERNEL}",
        )

    @property
    def stride(self) -> int:
        return self.kernel

    def output_size(self, size: int) -> int:
        return size // self.kernel


Layer = ConvLayer | PoolLayer


@dataclass(frozen=True)
class LayerGeometry:
    """Shapes and per-pass budget figures of one layer, as the compiler will emit it."""

    index: int
    layer: Layer
    in_channels: int
    in_height: int
    in_width: int
    out_channels: int
    out_height: int
    out_width: int

    @property
    def in_textures(self) -> int:
        return -(-self.in_channels // CHANNELS_PER_TEXTURE)

    @property
    def out_textures(self) -> int:
        return self.out_channels // CHANNELS_PER_TEXTURE

    @property
    def textures_per_pass(self) -> int:
        # A conv pass reads every input texture; a pool pass reads the one texture it reduces.
        return self.in_textures if isinstance(self.layer, ConvLayer) else 1

    @property
    def samples_per_pass(self) -> int:
        return self.textures_per_pass * self.layer.kernel * self.layer.kernel

    @property
    def passes(self) -> int:
        return self.out_textures

    @property
    def macs(self) -> int:
        """Multiply-adds of the whole layer (conv only; pooling has none)."""
        if not isinstance(self.layer, ConvLayer):
            return 0
        k = self.layer.kernel
        return self.out_channels * self.out_height * self.out_width * self.in_channels * k * k


@dataclass(frozen=True)
class EncoderSpec:
    """A MiniConv encoder: input geometry, frame stack and the layer list."""

    name: str
    height: int
    width: int
    frame_stack: int
    layers: tuple[Layer, ...]
    channels_per_frame: int = 3
    schema: int = field(default=SPEC_SCHEMA_VERSION)

    @property
    def in_channels(self) -> int:
        """Channels the first layer reads: each frame padded to one RGBA texture."""
        return CHANNELS_PER_TEXTURE * self.frame_stack

    @property
    def observation_channels(self) -> int:
        return self.channels_per_frame * self.frame_stack

    def validate(self) -> None:
        """Check the spec's own rules (not a device budget); raise ValueError naming the field."""
        _require(self.schema == SPEC_SCHEMA_VERSION,
                 f"schema = {self.schema!r}: this version reads schema {SPEC_SCHEMA_VERSION}")
        for name, value in (("height", self.height), ("width", self.width)):
            _require(isinstance(value, int) and 1 <= value <= 16384,
                     f"{name} = {value!r}: must be an integer in 1..16384")
        _require(isinstance(self.frame_stack, int) and 1 <= self.frame_stack <= 8,
                 f"frame_stack = {self.frame_stack!r}: must be an integer in 1..8")
        _require(self.channels_per_frame == 3,
                 f"channels_per_frame = {self.channels_per_frame!r}: frames are RGB (3)")
        _require(len(self.layers) >= 1, "layers: an encoder needs at least one layer")
        _require(isinstance(self.layers[-1], ConvLayer),
                 "layers[-1]: the last layer must be a conv (it sets the feature channels)")
        for i, layer in enumerate(self.layers):
            layer.validate(i)
        for g in self.geometry():
            _require(g.out_height >= 1 and g.out_width >= 1,
                     f"layers[{g.index}]: input {g.in_height}x{g.in_width} is too small for "
                     f"kernel {g.layer.kernel} (output would be {g.out_height}x{g.out_width})")

    def geometry(self) -> list[LayerGeometry]:
        """Per-layer shapes, from the input to the feature map."""
        out: list[LayerGeometry] = []
        c, h, w = self.in_channels, self.height, self.width
        for i, layer in enumerate(self.layers):
            oc = layer.out_channels if isinstance(layer, ConvLayer) else c
            oh, ow = layer.output_size(h), layer.output_size(w)
            out.append(LayerGeometry(i, layer, c, h, w, oc, oh, ow))
            c, h, w = oc, oh, ow
        return out

    @property
    def output_shape(self) -> tuple[int, int, int]:
        """(K, H', W') of the uint8 feature map the device sends."""
        last = self.geometry()[-1]
        return last.out_channels, last.out_height, last.out_width

    @property
    def macs(self) -> int:
        return sum(g.macs for g in self.geometry())

    def check_budget(self, profile: DeviceProfile) -> None:
        """Refuse a spec that does not fit `profile`, naming the layer, the figure and the limit."""
        self.validate()
        for name, value in (("height", self.height), ("width", self.width)):
            _require(value <= profile.max_texture_size,
                     f"{name} = {value}: exceeds {profile.name}'s max texture size "
                     f"{profile.max_texture_size}")
        for g in self.geometry():
            where = f"layers[{g.index}] ({g.layer.type} k={g.layer.kernel})"
            _require(g.textures_per_pass <= profile.max_textures,
                     f"{where}: {g.textures_per_pass} textures per pass exceeds "
                     f"{profile.name}'s limit of {profile.max_textures}")
            _require(g.samples_per_pass <= profile.max_samples,
                     f"{where}: {g.samples_per_pass} texture samples per pass "
                     f"(ceil({g.in_channels}/4) * {g.layer.kernel}^2) exceeds {profile.name}'s "
                     f"limit of {profile.max_samples}")

    def fits(self, profile: DeviceProfile) -> bool:
        try:
            self.check_budget(profile)
        except ValueError:
            return False
        return True

    def with_input(self, height: int, width: int) -> EncoderSpec:
        """The same layers on another input size (for example a 400x400 stress input)."""
        return EncoderSpec(self.name, height, width, self.frame_stack, self.layers,
                           self.channels_per_frame, self.schema)

    # --- JSON -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["layers"] = [asdict(layer) for layer in self.layers]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EncoderSpec:
        """Build and validate a spec from its JSON form; unknown fields are refused."""
        if not isinstance(data, dict):
            raise ValueError(f"encoder spec: expected an object, got {type(data).__name__}")
        data = dict(data)
        layers_raw = data.pop("layers", None)
        if not isinstance(layers_raw, list):
            raise ValueError(f"layers = {layers_raw!r}: must be a list of layer objects")
        layers: list[Layer] = []
        for i, raw in enumerate(layers_raw):
            raw = dict(raw)
            kind = raw.get("type")
            types = {"conv": ConvLayer, "pool": PoolLayer}
            if kind not in types:
                raise ValueError(f"layers[{i}].type = {kind!r}: must be 'conv' or 'pool'")
            try:
                layers.append(types[kind](**raw))
            except TypeError as exc:
                raise ValueError(f"layers[{i}]: {exc}") from None
        known = {"name", "height", "width", "frame_stack", "channels_per_frame", "schema"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"encoder spec: unknown fields {sorted(unknown)}")
        try:
            spec = cls(layers=tuple(layers), **data)
        except TypeError as exc:
            raise ValueError(f"encoder spec: {exc}") from None
        spec.validate()
        return spec

    @classmethod
    def from_json(cls, text: str) -> EncoderSpec:
        return cls.from_dict(json.loads(text))


def _miniconv(name: str, k_out: int, hidden: tuple[int, int]) -> EncoderSpec:
    return EncoderSpec(
        name=name,
        height=84,
        width=84,
        frame_stack=3,
        layers=(
            ConvLayer(hidden[0], kernel=3, stride=2),
            ConvLayer(hidden[1], kernel=3, stride=2),
            ConvLayer(k_out, kernel=3, stride=2),
        ),
    )


PRESETS: dict[str, EncoderSpec] = {
    # Three stride-2 stages on 84x84x(3 RGB frames): 42x42 -> 21x21 -> 11x11 x K.
    "miniconv-4": _miniconv("miniconv-4", 4, (8, 8)),
    "miniconv-16": _miniconv("miniconv-16", 16, (8, 16)),
}


def get_preset(name: str) -> EncoderSpec:
    """Return the preset encoder spec called `name` (ValueError listing the known presets)."""
    try:
        return PRESETS[name]
    except KeyError:
        known = ", ".join(sorted(PRESETS))
        raise ValueError(f"preset {name!r} is unknown; known presets: {known}") from None
