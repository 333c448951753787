"""UYVY (Y'CbCr 4:2:2) to RGB on the GPU, byte for byte as `device.capture.colour.decode_uyvy`.

The captured ``V4L2_PIX_FMT_UYVY`` buffer (H rows of W*2 bytes) is uploaded unchanged as an
RGBA8 texture of W/2 x H texels, each texel one 2-pixel group ``r, g, b, a = U, Y0, V, Y1``.
One fragment per output pixel reads its group's texel (NEAREST, at the texel centre), recovers
the four bytes exactly (`shaders.glsl.texel_bytes`), picks Y0 or Y1 by the parity of its column
and applies the integer formulas of `device.capture.colour` with the same fixed-point
coefficients (baked in as float literals, which hold them exactly)::

    y = Y - y_offset;  u = U - 128;  v = V - 128
    R = clamp(floor((cy*y + crv*v + 2**13) * 2**-14), 0, 255)     (G, B alike)

Every product and partial sum is an integer below 2**24 (colour.py's promise, checked by
`check_exact`), so ``highp float`` holds each exactly in any summation order, scaling by
2**-14 is exact and ``floor`` of it is numpy's arithmetic shift. The result is written as
``c / 255`` to an RGBA8 target (alpha 255), which stores byte ``c`` exactly.

This is a pass of its own, run before the bundle's preprocess pass: the Y'CbCr encoding is a
property of the capture (the V4L2 format's colorspace, ycbcr_enc and quantization fields), not
of the bundle, and the preprocess pass reads the converted frame as it reads any RGBA frame.
"""

from __future__ import annotations

import ctypes

import numpy as np

from device.capture.colour import SHIFT, TC358743_UYVY, Encoding, coefficients
from device.gl.egl import EGLContext
from shaders import glsl

_QUAD = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype=np.float32)
_EXACT_LIMIT = 1 << 24  # integers of magnitude up to 2**24 are exact in IEEE single


def check_exact(encoding: Encoding) -> None:
    """Raise if some intermediate of `encoding`'s decode could exceed what highp float holds
    exactly (the bound: every term's largest magnitude, summed)."""
    c = coefficients(encoding)
    y_max = max(255 - encoding.y_offset, encoding.y_offset)  # |Y - y_offset|
    bound = (c.cy * y_max + (1 << (SHIFT - 1))
             + 128 * (c.crv + c.cgu + c.cgv + c.cbu))
    if bound >= _EXACT_LIMIT:
        raise ValueError(f"{encoding}: decode intermediates reach {bound}, beyond 2**24; "
                         "highp float would round them")


def check_uyvy(buf: np.ndarray) -> np.ndarray:
    """`buf` as an (H, W*2) uint8 UYVY buffer (an (H, W, 2) one is reshaped); raise if it is
    not one (W must be even)."""
    buf = np.asarray(buf)
    if buf.dtype != np.uint8:
        raise ValueError(f"UYVY buffer dtype {buf.dtype}: must be uint8")
    if buf.ndim == 3 and buf.shape[2] == 2:
        buf = buf.reshape(buf.shape[0], buf.shape[1] * 2)
    if buf.ndim != 2 or buf.shape[1] % 4 or buf.shape[0] < 1 or buf.shape[1] < 4:
        raise ValueError(f"UYVY buffer shape {buf.shape}: expected (H, W*2) or (H, W, 2) "
                         "with W even")
    return buf


def uyvy_pass(d: glsl.Dialect, encoding: Encoding = TC358743_UYVY,
              rounding: str = "uniform-scale") -> str:
    """Fragment shader converting a UYVY texture to RGB (see the module for the formulas).

    Uniforms: u_uyvy (the W/2 x H RGBA8 texture of the buffer), u_size (the output's width W
    and height H in pixels), and `shaders.glsl.uniforms(rounding)`.
    """
    check_exact(encoding)
    c = coefficients(encoding)
    lit = glsl.float_literal
    return "".join([
        d.header(), d.fragment_prologue(),
        "uniform sampler2D u_uyvy;\nuniform vec2 u_size;\n",
        glsl.texel_bytes(d, rounding),
        f"// {encoding.matrix}, {'full' if encoding.full_range else 'limited'} range; "
        f"coefficients scaled by 2^{SHIFT}\n",
        f"const float CY = {lit(c.cy)};\n",
        f"const float CRV = {lit(c.crv)};\n",
        f"const float CGU = {lit(c.cgu)};\n",
        f"const float CGV = {lit(c.cgv)};\n",
        f"const float CBU = {lit(c.cbu)};\n",
        f"const float Y_OFFSET = {lit(encoding.y_offset)};\n",
        f"const float HALF = {lit(1 << (SHIFT - 1))};\n",
        f"const float INV_SCALE = {lit(2.0 ** -SHIFT)};  // exact: a power of two\n",
        "void main() {\n",
        "    vec2 o = floor(gl_FragCoord.xy);\n",
        "    float group = floor(o.x * 0.5);\n",
        "    float odd = o.x - 2.0 * group;  // 0: Y0, 1: Y1\n",
        "    vec4 t = texel_bytes(u_uyvy, vec2((group + 0.5) / (0.5 * u_size.x),"
        " (o.y + 0.5) / u_size.y));\n",
        "    float y = mix(t.g, t.a, odd) - Y_OFFSET;\n",
        "    float u = t.r - 128.0;\n",
        "    float v = t.b - 128.0;\n",
        "    float luma = CY * y + HALF;\n",
        "    vec3 rgb = floor(vec3(luma + CRV * v, luma - (CGU * u + CGV * v), luma + CBU * u)"
        " * INV_SCALE);\n",
        f"    {d.frag_color} = vec4(clamp(rgb, 0.0, 255.0) / 255.0, 1.0);\n",
        "}\n",
    ])


class UYVYConverter:
    """Converts UYVY buffers of one `encoding` to RGBA8 textures on a GLES context.

    `convert` uploads a buffer and draws the conversion into `target` (a texture the caller
    has allocated as RGBA8 W x H) or, without one, into a texture of the converter's own;
    `read_rgb` reads that result back. On a shared context the converter leaves attribute 0
    pointing at its own quad: a caller drawing afterwards re-binds its own (as
    `device.gl.executor.GLExecutor.bind_quad` does).
    """

    def __init__(self, encoding: Encoding = TC358743_UYVY, context: EGLContext | None = None,
                 glsl_version: str = "100", rounding: str = "uniform-scale") -> None:
        self.encoding = encoding
        self._own_context = context is None
        self.context = context or EGLContext(2)
        from OpenGL import GLES2 as gl

        self.gl = gl
        self._dialect = glsl.Dialect(glsl_version)
        self._program = self._vertex = self._vbo = 0
        self._source_tex = self._own_tex = self._fbo = 0
        self._source_size: tuple[int, int] | None = None
        self._own_size: tuple[int, int] | None = None
        self._attached = 0
        self._last: tuple[int, int, int] | None = None  # (texture, width, height) drawn
        try:
            self._setup(uyvy_pass(self._dialect, encoding, rounding), glsl.uniforms(rounding))
        except Exception:
            self.close()
            raise

    # --- setup ------------------------------------------------------------------------------
    def _shader(self, kind: int, source: str) -> int:
        gl = self.gl
        shader = gl.glCreateShader(kind)
        gl.glShaderSource(shader, source)
        gl.glCompileShader(shader)
        if not gl.glGetShaderiv(shader, gl.GL_COMPILE_STATUS):
            log = gl.glGetShaderInfoLog(shader)
            log = log.decode(errors="replace") if isinstance(log, bytes) else str(log)
            gl.glDeleteShader(shader)
            raise RuntimeError(f"UYVY pass: shader did not compile: {log.strip()}")
        return shader

    def _setup(self, fragment_source: str, uniforms: dict[str, float]) -> None:
        gl = self.gl
        self._vertex = self._shader(gl.GL_VERTEX_SHADER, self._dialect.vertex_shader())
        fragment = self._shader(gl.GL_FRAGMENT_SHADER, fragment_source)
        program = gl.glCreateProgram()
        gl.glAttachShader(program, self._vertex)
        gl.glAttachShader(program, fragment)
        gl.glBindAttribLocation(program, 0, "a_position")
        gl.glLinkProgram(program)
        gl.glDeleteShader(fragment)
        self._program = program
        if not gl.glGetProgramiv(program, gl.GL_LINK_STATUS):
            log = gl.glGetProgramInfoLog(program)
            log = log.decode(errors="replace") if isinstance(log, bytes) else str(log)
            raise RuntimeError(f"UYVY pass: program did not link: {log.strip()}")
        gl.glUseProgram(program)
        gl.glUniform1i(gl.glGetUniformLocation(program, "u_uyvy"), 0)
        for name, value in uniforms.items():
            gl.glUniform1f(gl.glGetUniformLocation(program, name), float(value))
        self._u_size = gl.glGetUniformLocation(program, "u_size")
        self._vbo = gl.glGenBuffers(1)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._vbo)
        gl.glBufferData(gl.GL_ARRAY_BUFFER, _QUAD.nbytes, _QUAD, gl.GL_STATIC_DRAW)
        self._source_tex = self._new_texture()
        self._fbo = gl.glGenFramebuffers(1)
        self._check_error("setup")

    def _new_texture(self) -> int:
        gl = self.gl
        tex = gl.glGenTextures(1)
        gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
        for pname, value in ((gl.GL_TEXTURE_MIN_FILTER, gl.GL_NEAREST),
                             (gl.GL_TEXTURE_MAG_FILTER, gl.GL_NEAREST),
                             (gl.GL_TEXTURE_WRAP_S, gl.GL_CLAMP_TO_EDGE),
                             (gl.GL_TEXTURE_WRAP_T, gl.GL_CLAMP_TO_EDGE)):
            gl.glTexParameteri(gl.GL_TEXTURE_2D, pname, value)
        return tex

    def _check_error(self, where: str) -> None:
        err = self.gl.glGetError()
        if err != self.gl.GL_NO_ERROR:
            raise RuntimeError(f"GL error 0x{err:x} during UYVY {where}")

    # --- per frame ----------------------------------------------------------------------------
    def _upload(self, buf: np.ndarray) -> tuple[int, int]:
        gl = self.gl
        h, w2 = buf.shape
        groups = w2 // 4
        gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
        gl.glActiveTexture(gl.GL_TEXTURE0)
        gl.glBindTexture(gl.GL_TEXTURE_2D, self._source_tex)
        data = np.ascontiguousarray(buf)
        if self._source_size != (groups, h):
            gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA, groups, h, 0, gl.GL_RGBA,
                            gl.GL_UNSIGNED_BYTE, data)
            self._source_size = (groups, h)
        else:
            gl.glTexSubImage2D(gl.GL_TEXTURE_2D, 0, 0, 0, groups, h, gl.GL_RGBA,
                               gl.GL_UNSIGNED_BYTE, data)
        return 2 * groups, h

    def _own_target(self, width: int, height: int) -> int:
        gl = self.gl
        if not self._own_tex:
            self._own_tex = self._new_texture()
        if self._own_size != (width, height):
            gl.glBindTexture(gl.GL_TEXTURE_2D, self._own_tex)
            gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA, width, height, 0, gl.GL_RGBA,
                            gl.GL_UNSIGNED_BYTE, None)
            self._own_size = (width, height)
        return self._own_tex

    def convert(self, buf: np.ndarray, target: int | None = None) -> int:
        """Upload the UYVY buffer `buf` (H, W*2) and draw its RGB into `target` (an RGBA8
        W x H texture; the converter's own when None). Returns the texture drawn into."""
        buf = check_uyvy(buf)
        gl = self.gl
        width, height = self._upload(buf)
        tex = self._own_target(width, height) if target is None else target
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self._fbo)
        if self._attached != tex:
            gl.glFramebufferTexture2D(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0,
                                      gl.GL_TEXTURE_2D, tex, 0)
            self._attached = tex
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"UYVY target framebuffer incomplete (status 0x{status:x})")
        gl.glDisable(gl.GL_BLEND)
        gl.glDisable(gl.GL_DITHER)
        gl.glViewport(0, 0, width, height)
        gl.glUseProgram(self._program)
        gl.glUniform2f(self._u_size, float(width), float(height))
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._vbo)
        gl.glEnableVertexAttribArray(0)
        gl.glVertexAttribPointer(0, 2, gl.GL_FLOAT, gl.GL_FALSE, 0, ctypes.c_void_p(0))
        gl.glActiveTexture(gl.GL_TEXTURE0)
        gl.glBindTexture(gl.GL_TEXTURE_2D, self._source_tex)
        gl.glDrawArrays(gl.GL_TRIANGLE_STRIP, 0, 4)
        self._check_error("convert")
        self._last = (tex, width, height)
        return tex

    def read_rgba(self) -> np.ndarray:
        """The last conversion's RGBA (H, W, 4) uint8 (alpha 255), read back with
        glReadPixels."""
        if self._last is None:
            raise RuntimeError("UYVY converter: nothing converted yet")
        gl = self.gl
        _, width, height = self._last
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self._fbo)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        out = np.empty((height, width, 4), dtype=np.uint8)
        gl.glReadPixels(0, 0, width, height, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, out)
        return out

    def read_rgb(self) -> np.ndarray:
        """The last conversion's RGB (H, W, 3) uint8, as `decode_uyvy` returns it."""
        return np.ascontiguousarray(self.read_rgba()[..., :3])

    def to_rgb(self, buf: np.ndarray) -> np.ndarray:
        """Convert `buf` into the converter's own texture and read it back (H, W, 3)."""
        self.convert(buf)
        return self.read_rgb()

    def close(self) -> None:
        """Delete the converter's GL objects (and its context, if it made one)."""
        if getattr(self, "context", None) is None:
            return
        gl = self.gl
        if self._program:
            gl.glDeleteProgram(self._program)
        if self._vertex:
            gl.glDeleteShader(self._vertex)
        if self._fbo:
            gl.glDeleteFramebuffers(1, [self._fbo])
        textures = [t for t in (self._source_tex, self._own_tex) if t]
        if textures:
            gl.glDeleteTextures(len(textures), textures)
        if self._vbo:
            gl.glDeleteBuffers(1, [self._vbo])
        if self._own_context:
            self.context.close()
        self.context = None

    def __enter__(self) -> UYVYConverter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
