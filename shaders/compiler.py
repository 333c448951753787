"""The MiniConv -> GLSL compiler: spec + weights + profile -> a deterministic bundle.

Pass order: the preprocess pass (captured frame -> newest slot of the frame stack), then each
layer's passes, one per four output channels. The last layer renders into one atlas texture,
output texture t at columns [t * W', (t + 1) * W'), so the whole feature map is read back with a
single glReadPixels.
"""

from __future__ import annotations

import numpy as np

from shaders import glsl
from shaders.bundle import Bundle
from shaders.manifest import (
    BUNDLE_SCHEMA_VERSION,
    BundleManifest,
    InputGeometry,
    OutputLayout,
    PassEntry,
    PreprocessEntry,
    TextureSize,
)
from shaders.preprocess import RESCALE_HEADROOM, Preprocess
from shaders.profiles import DeviceProfile, get_profile
from shaders.spec import ConvLayer, EncoderSpec
from shaders.tensorfile import tensors_to_bytes
from shaders.weights import check_weights, weight_names

VERTEX_SHADER = "vertex.glsl"
PREPROCESS_SHADER = "preprocess.glsl"
WEIGHTS_FILE = "weights.safetensors"
OUTPUT_TEXTURE = "features"


def preprocess_taps(preprocess: Preprocess, spec: EncoderSpec,
                    profile: DeviceProfile) -> tuple[int, int]:
    """The preprocess pass's taps per axis, refused when they exceed the profile's budget.

    With the task's window known, the taps leave room for the window drawn up to
    `RESCALE_HEADROOM` larger (the device finds a rescaled window again) where the budget
    allows; else they are the window's own.
    """
    rows, cols = preprocess.taps(spec.height, spec.width, RESCALE_HEADROOM)
    if rows * cols > profile.max_samples:
        rows, cols = preprocess.taps(spec.height, spec.width)
    if rows * cols > profile.max_samples:
        w = preprocess.window(*preprocess.frame_size) if preprocess.frame_size else None
        source = f"a {w.width}x{w.height} window" if w else "the frame"
        raise ValueError(f"preprocess: the area filter from {source} to {spec.width}x"
                         f"{spec.height} needs {rows}x{cols} = {rows * cols} samples per texel; "
                         f"profile {profile.name} allows {profile.max_samples} (crop a smaller "
                         "window or use filter = 'nearest')")
    return rows, cols


def compile_encoder(spec: EncoderSpec, weights: dict[str, np.ndarray],
                    profile: DeviceProfile | str, rounding: str = "uniform-scale",
                    preprocess: Preprocess | None = None) -> Bundle:
    """Compile a checked spec and its weights for `profile` into a bundle.

    `rounding` picks how a sampled texel is rounded back to its byte (see `glsl.texel_bytes`):
    "uniform-scale" (the default) or "constant-scale", the earlier and on llvmpipe slower
    formulation of the same arithmetic, kept for side-by-side benchmarks. `preprocess` is the
    training run's filter and crop window (nearest, whole frame by default); the manifest
    records it, with the taps per axis the pass was compiled for.
    """
    if isinstance(profile, str):
        profile = get_profile(profile)
    glsl.check_rounding(rounding)
    spec.check_budget(profile)
    preprocess = preprocess or Preprocess()
    taps = preprocess_taps(preprocess, spec, profile)
    weights = check_weights(spec, weights)
    dialect = glsl.Dialect(profile.glsl_version)
    files: dict[str, bytes] = {
        VERTEX_SHADER: dialect.vertex_shader().encode(),
        PREPROCESS_SHADER: glsl.preprocess_pass(dialect, spec.height, spec.width, rounding,
                                                preprocess.filter, taps).encode(),
        WEIGHTS_FILE: tensors_to_bytes(weights),
    }
    stack = [f"stack{i}" for i in range(spec.frame_stack)]
    textures: dict[str, TextureSize] = {
        name: TextureSize(spec.width, spec.height) for name in stack}
    passes: list[PassEntry] = [PassEntry(
        name="preprocess", shader=PREPROCESS_SHADER, layer=None,
        inputs=("frame",), output="stack[newest]", viewport=(0, 0, spec.width, spec.height),
        samples=taps[0] * taps[1], textures=1, macs=0,
    )]
    geometry = spec.geometry()
    inputs = stack
    for g in geometry:
        last = g.index == len(geometry) - 1
        outs = []
        if last:
            textures[OUTPUT_TEXTURE] = TextureSize(g.out_width * g.out_textures, g.out_height)
        for t in range(g.out_textures):
            x_offset = t * g.out_width if last else 0
            if isinstance(g.layer, ConvLayer):
                w, b = (weights[n] for n in weight_names(g.index))
                source = glsl.conv_pass(dialect, g, t, w, b, x_offset, rounding)
                pass_inputs = inputs
                macs = g.macs // g.out_textures
            else:
                source = glsl.pool_pass(dialect, g, x_offset, rounding)
                pass_inputs = [inputs[t]]
                macs = 0
            name = f"layer{g.index}_{g.layer.type}_out{t}"
            shader = f"{name}.glsl"
            files[shader] = source.encode()
            out_name = OUTPUT_TEXTURE if last else f"layer{g.index}_t{t}"
            if not last:
                textures[out_name] = TextureSize(g.out_width, g.out_height)
            outs.append(out_name)
            passes.append(PassEntry(
                name=name, shader=shader, layer=g.index, inputs=tuple(pass_inputs),
                output=out_name, viewport=(x_offset, 0, g.out_width, g.out_height),
                samples=g.samples_per_pass, textures=g.textures_per_pass, macs=macs,
                quant_scale=1.0 / 255.0,
            ))
        inputs = outs
    k, h, w = spec.output_shape
    manifest = BundleManifest(
        schema_version=BUNDLE_SCHEMA_VERSION,
        profile=profile.name,
        glsl_version=profile.glsl_version,
        gles_major=profile.gles_major,
        encoder=spec,
        input=InputGeometry(spec.height, spec.width, spec.frame_stack, spec.channels_per_frame,
                            frame_format="RGBA8",
                            preprocess=f"{preprocess.filter} resize of a crop window "
                                       "(shaders.preprocess)"),
        # Read by every executor; a bundle without it (schema 1, 2) is nearest, whole frame.
        preprocess=PreprocessEntry(preprocess, taps),
        rounding=rounding,
        # Set by the executor on every pass's program that declares them.
        uniforms=glsl.uniforms(rounding),
        vertex_shader=VERTEX_SHADER,
        weights=WEIGHTS_FILE,
        textures=textures,
        passes=tuple(passes),
        output=OutputLayout(
            texture=OUTPUT_TEXTURE, shape=(k, h, w), dtype="uint8",
            bytes=k * h * w, scale=1.0 / 255.0,
            layout="channel c is RGBA component c % 4 of atlas columns "
                   "[(c // 4) * W, (c // 4 + 1) * W); rows top to bottom",
        ),
    )
    return Bundle.create(manifest.to_dict(), files)
