"""GLSL source generation for MiniConv passes, in GLSL ES 1.00 and GLSL ES 3.00.

Every pass draws one full-viewport quad. A fragment at ``gl_FragCoord.xy = (x + 0.5, y + 0.5)``
computes output texel (x, y) of four channels; row y of every texture is row y of the numpy
arrays (no flips anywhere). Inputs are sampled with NEAREST filtering at texel centres; zero
padding is an explicit mask because CLAMP_TO_EDGE would repeat the edge texel.
"""

from __future__ import annotations

import numpy as np

from shaders.spec import ConvLayer, LayerGeometry, PoolLayer


def float_literal(value: float) -> str:
    """A GLSL float literal that parses back to exactly the same float32."""
    v = np.float32(value)
    text = np.format_float_scientific(v, unique=True, trim="-")  # shortest exact float32 repr
    mantissa, _, exponent = text.partition("e")
    if "." not in mantissa:
        mantissa += ".0"
    return f"{mantissa}e{int(exponent)}" if exponent and int(exponent) != 0 else mantissa


GLSL_VERSIONS = ("100", "300 es")  # GLSL ES 1.00 (GLES 2) and 3.00 (GLES 3)


class Dialect:
    """The handful of spellings that differ between GLSL ES 1.00 and 3.00."""

    def __init__(self, glsl_version: str) -> None:
        if glsl_version not in GLSL_VERSIONS:
            raise ValueError(f"glsl_version = {glsl_version!r}: must be '100' or '300 es'")
        self.version = glsl_version
        self.es3 = glsl_version == "300 es"

    def header(self) -> str:
        return f"#version {self.version}\nprecision highp float;\nprecision highp int;\n"

    def fragment_prologue(self) -> str:
        return "out vec4 fragColor;\n" if self.es3 else ""

    @property
    def texture(self) -> str:
        return "texture" if self.es3 else "texture2D"

    @property
    def frag_color(self) -> str:
        return "fragColor" if self.es3 else "gl_FragColor"

    def vertex_shader(self) -> str:
        attr = "in" if self.es3 else "attribute"
        return (f"#version {self.version}\nprecision highp float;\n{attr} vec2 a_position;\n"
                "void main() {\n    gl_Position = vec4(a_position, 0.0, 1.0);\n}\n")


BYTE_SCALE_UNIFORM = "u_byte_scale"
ROUNDINGS = ("uniform-scale", "constant-scale")
# Scalar operations per texel sample spent recovering its byte: a vec4 multiply-add and a vec4
# floor (the cost model's per-sample term).
SAMPLE_OPS = 8


def check_rounding(rounding: str) -> str:
    """Return `rounding` if it names a known sample-rounding formulation, else raise."""
    if rounding not in ROUNDINGS:
        raise ValueError(f"rounding = {rounding!r}: must be one of {', '.join(ROUNDINGS)}")
    return rounding


def texel_bytes(d: Dialect, rounding: str = "uniform-scale") -> str:
    """GLSL helper returning the exact bytes 0..255 of a texel.

    Texture units may return unorm8 values with a few bits of error (llvmpipe returns byte q
    as 257q truncated to 11 significant bits, over 65536: up to 1/8 of a byte low); rounding
    recovers the stored byte exactly, so sampling precision never matters. With
    "uniform-scale" the 255 is the uniform `u_byte_scale` (the manifest's `uniforms` give its
    value): the arithmetic, and so every byte, is the same as with the literal
    ("constant-scale", the earlier formulation), but llvmpipe compiles a rounding fed by a
    texel through compile-time-constant arithmetic into code about 6x slower per pass.
    """
    if check_rounding(rounding) == "uniform-scale":
        decl, scale = f"uniform float {BYTE_SCALE_UNIFORM};\n", BYTE_SCALE_UNIFORM
    else:
        decl, scale = "", "255.0"
    return (f"{decl}vec4 texel_bytes(sampler2D s, vec2 uv) {{\n"
            f"    return floor({d.texture}(s, uv) * {scale} + 0.5);\n}}\n")


def uniforms(rounding: str) -> dict[str, float]:
    """Uniforms (name: value) the executor sets on every pass compiled with `rounding`."""
    return {BYTE_SCALE_UNIFORM: 255.0} if check_rounding(rounding) == "uniform-scale" else {}


STORE_RGBA8 = """vec4 store_rgba8(vec4 z) {
    // Round as the spec defines, so the RGBA8 target receives exact multiples of 1/255.
    return floor(clamp(z, 0.0, 1.0) * 255.0 + 0.5) / 255.0;
}
"""


def _vec2(x: float, y: float) -> str:
    return f"vec2({float_literal(x)}, {float_literal(y)})"


def _axis_masks(size: int, out_size: int, stride: int, pad: int, kernel: int) -> list[bool]:
    """For each kernel offset: can a tap at that offset fall outside [0, size)?"""
    needs = []
    for d in range(kernel):
        lo, hi = d - pad, (out_size - 1) * stride - pad + d
        needs.append(lo < 0 or hi > size - 1)
    return needs


def conv_pass(d: Dialect, g: LayerGeometry, out_texture: int, weight: np.ndarray,
              bias: np.ndarray, x_offset: int = 0, rounding: str = "uniform-scale") -> str:
    """Fragment shader for output texture `out_texture` (channels 4t..4t+3) of a conv layer."""
    layer = g.layer
    assert isinstance(layer, ConvLayer)
    k, s = layer.kernel, layer.stride
    pad_y, pad_x = layer.pad_before(g.in_height), layer.pad_before(g.in_width)
    mask_x = _axis_masks(g.in_width, g.out_width, s, pad_x, k)
    mask_y = _axis_masks(g.in_height, g.out_height, s, pad_y, k)
    oc = slice(4 * out_texture, 4 * out_texture + 4)
    lines = [d.header(), d.fragment_prologue()]
    lines += [f"uniform sampler2D u_in{j};\n" for j in range(g.in_textures)]
    lines.append(f"const vec2 IN_SIZE = {_vec2(g.in_width, g.in_height)};\n")
    lines.append(STORE_RGBA8)
    lines.append(texel_bytes(d, rounding))
    lines.append("float inside(float p, float size) {\n"
                 "    return step(0.0, p) * step(p, size - 1.0);\n}\n")
    lines.append("void main() {\n")
    lines.append(f"    vec2 o = floor(gl_FragCoord.xy) - {_vec2(x_offset, 0)};\n")
    lines.append(f"    vec2 base = o * {float_literal(s)} - {_vec2(pad_x, pad_y)};\n")
    b = bias[oc]
    lines.append("    vec4 bias = vec4(" + ", ".join(float_literal(v) for v in b) + ");\n")
    lines.append("    vec4 acc = vec4(0.0);  // in byte units: sum of w * (255 * x)\n")
    for dx in range(k):
        if mask_x[dx]:
            lines.append(f"    float mx{dx} = inside(base.x + {float_literal(dx)}, IN_SIZE.x);\n")
    for dy in range(k):
        if mask_y[dy]:
            lines.append(f"    float my{dy} = inside(base.y + {float_literal(dy)}, IN_SIZE.y);\n")
    for dy in range(k):
        for dx in range(k):
            lines.append(f"    {{\n        vec2 uv = (base + {_vec2(dx + 0.5, dy + 0.5)}) "
                         "/ IN_SIZE;\n")
            terms = []
            for j in range(g.in_textures):
                cols = []
                for c in range(4):
                    ic = 4 * j + c
                    col = weight[oc, ic, dy, dx] if ic < g.in_channels else np.zeros(4)
                    cols.append("vec4(" + ", ".join(float_literal(v) for v in col) + ")")
                terms.append(f"mat4({', '.join(cols)}) * texel_bytes(u_in{j}, uv)")
            tap = "\n            + ".join(terms)
            mask = [m for m, need in ((f"mx{dx}", mask_x[dx]), (f"my{dy}", mask_y[dy])) if need]
            if mask:
                lines.append(f"        acc += ({' * '.join(mask)}) * ({tap});\n    }}\n")
            else:
                lines.append(f"        acc += {tap};\n    }}\n")
    lines.append("    vec4 y = bias + acc / 255.0;\n")
    scale = float_literal(layer.scale)
    z = f"0.5 + {scale} * y" if layer.activation == "clamp" else f"{scale} * y"
    lines.append(f"    {d.frag_color} = store_rgba8({z});\n}}\n")
    return "".join(lines)


def pool_pass(d: Dialect, g: LayerGeometry, x_offset: int = 0,
              rounding: str = "uniform-scale") -> str:
    """Fragment shader pooling one RGBA8 texture (bound as u_in0) with a k x k, stride-k window."""
    layer = g.layer
    assert isinstance(layer, PoolLayer)
    k, n = layer.kernel, layer.kernel * layer.kernel
    lines = [d.header(), d.fragment_prologue(), "uniform sampler2D u_in0;\n",
             texel_bytes(d, rounding),
             f"const vec2 IN_SIZE = {_vec2(g.in_width, g.in_height)};\n", "void main() {\n",
             f"    vec2 o = floor(gl_FragCoord.xy) - {_vec2(x_offset, 0)};\n",
             f"    vec2 base = o * {float_literal(k)};\n"]
    taps = [f"texel_bytes(u_in0, (base + {_vec2(dx + 0.5, dy + 0.5)}) / IN_SIZE)"
            for dy in range(k) for dx in range(k)]
    if layer.mode == "max":
        lines.append(f"    vec4 m = {taps[0]};\n")
        lines += [f"    m = max(m, {t});\n" for t in taps[1:]]
        lines.append(f"    {d.frag_color} = m / 255.0;\n}}\n")
    else:
        lines.append("    vec4 total = vec4(0.0);\n")
        # Sum exact integer bytes, then round as integers do: floor((sum + n / 2) / n).
        lines += [f"    total += {t};\n" for t in taps]
        lines.append(f"    {d.frag_color} = floor((total + {float_literal(n // 2)}) / "
                     f"{float_literal(n)}) / 255.0;\n}}\n")
    return "".join(lines)


def preprocess_pass(d: Dialect, out_height: int, out_width: int,
                    rounding: str = "uniform-scale", filter: str = "nearest",
                    taps: tuple[int, int] = (1, 1)) -> str:
    """Fragment shader of the preprocess step (see `shaders.preprocess` for the formulas).

    Uniforms: u_frame (the captured frame), u_src_size (its width, height), u_crop (x, y, width,
    height of the window in source pixels).

    The area filter is one pass of ``taps`` = (rows, columns) box taps per output texel, a
    constant loop (GLSL ES 1.00 has no loops of uniform length) whose taps beyond the texel's
    box are masked out. One pass, not a mip level or a separable pair: GLES 2 gives mipmaps of
    non-power-of-two frames only without their levels, and a row pass would store its means
    in RGBA8, rounding twice; NEAREST sampling at texel centres reads exact texels as
    texelFetch would. The caller keeps ``rows * columns`` within the profile's sample budget.
    """
    out = _vec2(out_width, out_height)
    head = [d.header(), d.fragment_prologue(),
            "uniform sampler2D u_frame;\nuniform vec2 u_src_size;\nuniform vec4 u_crop;\n",
            texel_bytes(d, rounding), f"const vec2 OUT_SIZE = {out};\n", "void main() {\n",
            "    vec2 o = floor(gl_FragCoord.xy);\n"]
    if filter == "nearest":
        body = [
            "    // The guard 1/(4 * OUT_SIZE) absorbs float rounding, never moving the exact "
            "floor.\n",
            "    vec2 q = floor((2.0 * o + 1.0) * u_crop.zw / (2.0 * OUT_SIZE)"
            " + 1.0 / (4.0 * OUT_SIZE));\n",
            "    vec4 c = texel_bytes(u_frame, (u_crop.xy + q + 0.5) / u_src_size);\n"]
    elif filter == "area":
        rows, cols = taps
        body = [
            "    // Box edges: exact quotients are multiples of 1/OUT_SIZE; the guard is half "
            "that.\n",
            "    vec2 guard = 1.0 / (2.0 * OUT_SIZE);\n",
            "    vec2 lo = floor(o * u_crop.zw / OUT_SIZE + guard);\n",
            "    vec2 n = max(floor((o + 1.0) * u_crop.zw / OUT_SIZE + guard) - lo, 1.0);\n",
            "    vec4 total = vec4(0.0);\n",
            f"    for (int j = 0; j < {rows}; j++) {{\n",
            f"        for (int i = 0; i < {cols}; i++) {{\n",
            "            vec2 t = vec2(float(i), float(j));\n",
            "            vec2 inside = step(t + 0.5, n);\n",
            "            total += inside.x * inside.y\n"
            "                * texel_bytes(u_frame, (u_crop.xy + lo + t + 0.5) / u_src_size);\n",
            "        }\n    }\n",
            "    float count = n.x * n.y;\n",
            "    // Integer mean rounded half up; + 0.5 keeps the quotient off every integer.\n",
            "    vec4 c = floor((total + floor(count * 0.5) + 0.5) / count);\n"]
    else:
        raise ValueError(f"filter = {filter!r}: must be 'nearest' or 'area'")
    return "".join(head + body + [f"    {d.frag_color} = vec4(c.rgb / 255.0, 0.0);\n}}\n"])


def null_pass(d: Dialect) -> str:
    """A pass that samples nothing, for measuring the executor's fixed cost per pass."""
    return "".join([d.header(), d.fragment_prologue(), "void main() {\n",
                    f"    {d.frag_color} = vec4(0.0);\n}}\n"])
