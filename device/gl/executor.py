"""The device's GL executor: runs a verified encoder bundle as GLES fragment passes.

Programs are compiled once, textures and framebuffers live across frames, the last frames of the
stack stay on the GPU (a ring of textures; each new frame is preprocessed into the oldest slot),
and the feature map is read back with one glReadPixels. Same interface as
`shaders.reference.NumpyExecutor` (`shaders.executor.Executor`), plus `push_uyvy`.
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass

import numpy as np

from device.capture.colour import TC358743_UYVY, Encoding
from device.gl.egl import EGLContext, EGLUnavailable
from device.gl.objects import count_gl_objects
from device.gl.renderer import (
    RENDERER_CHECKS,
    GLVersionRefused,
    RendererRefused,
    check_renderer,
    gles_refusal,
)
from device.gl.uyvy import UYVYConverter, check_uyvy
from shaders import glsl
from shaders.bundle import Bundle
from shaders.executor import check_observation
from shaders.manifest import BundleManifest
from shaders.preprocess import CropWindow, check_frame, check_taps, fits_taps
from shaders.profiles import PROFILES

_QUAD = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype=np.float32)


class ShaderError(RuntimeError):
    """A pass's shader did not compile or link; the message has the pass and the driver log."""


@dataclass
class _Pass:
    name: str
    program: int
    fbo: int
    viewport: tuple[int, int, int, int]
    inputs: list[str]  # texture names; "stack" entries are resolved through the ring


class GLExecutor:
    """Runs `bundle` on a headless GLES context (created unless one is given).

    `renderer` is the check of the context's GL renderer against the bundle's profile
    (`device.gl.renderer`: "any", "gpu" or "auto"); a refused renderer raises
    `device.gl.renderer.RendererRefused` before anything is compiled, and a context (made or
    given) below the bundle's GLES version `device.gl.renderer.GLVersionRefused`. The context
    is made on the profile's preferred EGL platform unless ``EGL_PLATFORM`` names one.
    """

    name = "gl"

    def __init__(self, bundle: Bundle, context: EGLContext | None = None,
                 null_passes: bool = False, renderer: str = "any") -> None:
        m = bundle.parsed_manifest()
        self.bundle = bundle
        self.spec = m.encoder
        self.preprocess_config, self._taps = m.preprocess_config
        profile = PROFILES.get(m.profile)
        if renderer not in RENDERER_CHECKS:  # before a context is made
            raise ValueError(f"renderer = {renderer!r}: must be one of "
                             f"{', '.join(RENDERER_CHECKS)}")
        self._own_context = context is None
        try:
            self.context = context or EGLContext(
                m.gles_major, prefer=profile.egl_platform if profile else "surfaceless")
        except EGLUnavailable as exc:
            if m.gles_major < 3:
                raise
            raise GLVersionRefused(gles_refusal(m.profile, m.gles_major, str(exc))) from None
        if self.context.gles_major < m.gles_major:
            raise GLVersionRefused(gles_refusal(
                m.profile, m.gles_major, f"the context given is GLES {self.context.gles_major}"))
        try:
            self.renderer_check = check_renderer(self.context, m.profile, renderer)
        except RendererRefused:
            if self._own_context:
                self.context.close()
            self.context = None
            raise
        from OpenGL import GLES2 as gl

        self.gl = gl
        self._dialect = glsl.Dialect(m.glsl_version)
        self._null = null_passes
        self._stack_names = [f"stack{i}" for i in range(self.spec.frame_stack)]
        self._ring = list(range(self.spec.frame_stack))  # ring[j] = slot holding frame j
        self._filled = False
        self._frame_size: tuple[int, int, int] | None = None
        self.passes: list[_Pass] = []
        self.textures: dict[str, int] = {}
        self.fbos: dict[str, int] = {}
        self._uyvy: dict[Encoding, UYVYConverter] = {}  # one conversion pass per encoding
        try:
            self._setup(m)
        except Exception:
            self.close()  # release what was created before the failure
            raise

    # --- setup ------------------------------------------------------------------------------
    def _compile(self, kind: int, source: str, pass_name: str) -> int:
        gl = self.gl
        shader = gl.glCreateShader(kind)
        gl.glShaderSource(shader, source)
        gl.glCompileShader(shader)
        if not gl.glGetShaderiv(shader, gl.GL_COMPILE_STATUS):
            log = gl.glGetShaderInfoLog(shader)
            log = log.decode(errors="replace") if isinstance(log, bytes) else str(log)
            raise ShaderError(f"pass {pass_name}: shader did not compile: {log.strip()}")
        return shader

    def _link(self, vertex: int, fragment_source: str, pass_name: str) -> int:
        gl = self.gl
        fragment = self._compile(gl.GL_FRAGMENT_SHADER, fragment_source, pass_name)
        program = gl.glCreateProgram()
        gl.glAttachShader(program, vertex)
        gl.glAttachShader(program, fragment)
        gl.glBindAttribLocation(program, 0, "a_position")
        gl.glLinkProgram(program)
        if not gl.glGetProgramiv(program, gl.GL_LINK_STATUS):
            log = gl.glGetProgramInfoLog(program)
            log = log.decode(errors="replace") if isinstance(log, bytes) else str(log)
            raise ShaderError(f"pass {pass_name}: program did not link: {log.strip()}")
        gl.glDeleteShader(fragment)
        return program

    def _texture(self, width: int, height: int) -> int:
        gl = self.gl
        tex = gl.glGenTextures(1)
        gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
        for pname, value in ((gl.GL_TEXTURE_MIN_FILTER, gl.GL_NEAREST),
                             (gl.GL_TEXTURE_MAG_FILTER, gl.GL_NEAREST),
                             (gl.GL_TEXTURE_WRAP_S, gl.GL_CLAMP_TO_EDGE),
                             (gl.GL_TEXTURE_WRAP_T, gl.GL_CLAMP_TO_EDGE)):
            gl.glTexParameteri(gl.GL_TEXTURE_2D, pname, value)
        gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA, width, height, 0, gl.GL_RGBA,
                        gl.GL_UNSIGNED_BYTE, None)
        return tex

    def _framebuffer(self, tex: int) -> int:
        gl = self.gl
        fbo = gl.glGenFramebuffers(1)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, fbo)
        gl.glFramebufferTexture2D(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_TEXTURE_2D,
                                  tex, 0)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"framebuffer incomplete (status 0x{status:x})")
        return fbo

    def _setup(self, m: BundleManifest) -> None:
        gl = self.gl
        gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        gl.glDisable(gl.GL_BLEND)
        gl.glDisable(gl.GL_DEPTH_TEST)
        gl.glDisable(gl.GL_DITHER)  # dithering may perturb RGBA8 writes
        self._vbo = gl.glGenBuffers(1)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._vbo)
        gl.glBufferData(gl.GL_ARRAY_BUFFER, _QUAD.nbytes, _QUAD, gl.GL_STATIC_DRAW)
        self.bind_quad()

        for name, size in m.textures.items():
            self.textures[name] = self._texture(size.width, size.height)
            self.fbos[name] = self._framebuffer(self.textures[name])
        self.textures["frame"] = self._texture(1, 1)

        vertex = self._compile(gl.GL_VERTEX_SHADER, self.bundle.text(m.vertex_shader),
                               "vertex")
        self._vertex = vertex
        for p in m.passes:
            source = self.bundle.text(p.shader)
            if self._null and p.layer is not None:
                source = glsl.null_pass(self._dialect)
            program = self._link(vertex, source, p.name)
            gl.glUseProgram(program)
            for name, value in (m.uniforms or {}).items():
                loc = gl.glGetUniformLocation(program, name)
                if loc >= 0:
                    gl.glUniform1f(loc, float(value))
            for j in range(len(p.inputs)):
                loc = gl.glGetUniformLocation(program, f"u_in{j}")
                if loc >= 0:
                    gl.glUniform1i(loc, j)
            x, y, w, h = p.viewport
            viewport = (x, y, 1, 1) if self._null and p.layer is not None else (x, y, w, h)
            fbo = self.fbos.get(p.output, 0)
            self.passes.append(_Pass(p.name, program, fbo, viewport, list(p.inputs)))
        pre = self.passes[0]
        self._preprocess = pre
        gl.glUseProgram(pre.program)
        gl.glUniform1i(gl.glGetUniformLocation(pre.program, "u_frame"), 0)
        self._u_src_size = gl.glGetUniformLocation(pre.program, "u_src_size")
        self._u_crop = gl.glGetUniformLocation(pre.program, "u_crop")
        self._layer_passes = self.passes[1:]
        # Bound texture ids per pass, for the common case of the ring in order 0..S-1.
        out = m.output
        k, h, w = out.shape
        self._out_tex = out.texture
        self._atlas = np.empty((h, w * (k // 4), 4), dtype=np.uint8)
        self._rgba = np.zeros((self.spec.height, self.spec.width, 4), dtype=np.uint8)
        self._check_error("setup")

    def bind_quad(self) -> None:
        """Point attribute 0 at this executor's quad. GLES 2 keeps it in the context, so
        another executor on the same context (or its `close`) may have moved it."""
        gl = self.gl
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._vbo)
        gl.glEnableVertexAttribArray(0)
        gl.glVertexAttribPointer(0, 2, gl.GL_FLOAT, gl.GL_FALSE, 0, ctypes.c_void_p(0))

    def _check_error(self, where: str) -> None:
        err = self.gl.glGetError()
        if err != self.gl.GL_NO_ERROR:
            raise RuntimeError(f"GL error 0x{err:x} during {where}")

    # --- per frame ----------------------------------------------------------------------------
    @property
    def output_shape(self) -> tuple[int, int, int]:
        return self.spec.output_shape

    @property
    def layer_pass_names(self) -> list[str]:
        return [p.name for p in self._layer_passes]

    def reset(self) -> None:
        self._filled = False
        self._ring = list(range(self.spec.frame_stack))

    def _texture_ids(self, names: list[str]) -> list[int]:
        out = []
        for name in names:
            if name.startswith("stack"):
                name = self._stack_names[self._ring[int(name[5:])]]
            out.append(self.textures[name])
        return out

    def _draw(self, p: _Pass, texture_ids: list[int]) -> None:
        gl = self.gl
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, p.fbo)
        gl.glViewport(*p.viewport)
        gl.glUseProgram(p.program)
        for unit, tex in enumerate(texture_ids):
            gl.glActiveTexture(gl.GL_TEXTURE0 + unit)
            gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
        gl.glDrawArrays(gl.GL_TRIANGLE_STRIP, 0, 4)

    def run_layers(self, timings: list[float] | None = None) -> None:
        """Draw every layer pass on the current stack; with `timings`, time each (glFinish)."""
        gl = self.gl
        self.bind_quad()
        for p in self._layer_passes:
            t0 = time.perf_counter() if timings is not None else 0.0
            self._draw(p, self._texture_ids(p.inputs))
            if timings is not None:
                gl.glFinish()
                timings.append(time.perf_counter() - t0)

    def read_features(self) -> np.ndarray:
        """glReadPixels of the feature atlas -> (K, H', W') uint8."""
        gl = self.gl
        h, aw, _ = self._atlas.shape
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbos[self._out_tex])
        gl.glReadPixels(0, 0, aw, h, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, self._atlas)
        k, oh, ow = self.spec.output_shape
        # A fresh array: callers keep feature maps while the atlas buffer is reused.
        planes = self._atlas.reshape(oh, k // 4, ow, 4).transpose(1, 3, 0, 2)
        return np.array(planes, copy=True).reshape(k, oh, ow)

    def check_stack(self, stack: np.ndarray) -> None:
        check_observation(self.spec, stack)

    def upload_stack(self, stack: np.ndarray) -> None:
        """Upload an already preprocessed (H, W, 3*S) observation into the stack textures."""
        self.check_stack(stack)
        gl = self.gl
        self._ring = list(range(self.spec.frame_stack))
        for j, name in enumerate(self._stack_names):
            self._rgba[..., :3] = stack[..., 3 * j: 3 * j + 3]
            gl.glBindTexture(gl.GL_TEXTURE_2D, self.textures[name])
            gl.glTexSubImage2D(gl.GL_TEXTURE_2D, 0, 0, 0, self.spec.width, self.spec.height,
                               gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, self._rgba)

    def encode_stack(self, stack: np.ndarray) -> np.ndarray:
        """Encode a preprocessed (H, W, 3*S) uint8 observation -> (K, H', W') uint8.

        It replaces the frame stack: the next `push_frame` starts a new one.
        """
        self.upload_stack(stack)
        self.run_layers()
        features = self.read_features()
        self.reset()
        return features

    def upload_frame(self, frame: np.ndarray) -> None:
        check_frame(frame)
        gl = self.gl
        h, w, c = frame.shape
        fmt = gl.GL_RGBA if c == 4 else gl.GL_RGB
        gl.glActiveTexture(gl.GL_TEXTURE0)
        gl.glBindTexture(gl.GL_TEXTURE_2D, self.textures["frame"])
        frame = np.ascontiguousarray(frame)
        if self._frame_size != (h, w, c):
            gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, fmt, w, h, 0, fmt, gl.GL_UNSIGNED_BYTE, frame)
            self._frame_size = (h, w, c)
        else:
            gl.glTexSubImage2D(gl.GL_TEXTURE_2D, 0, 0, 0, w, h, fmt, gl.GL_UNSIGNED_BYTE, frame)

    def upload_uyvy(self, buf: np.ndarray, encoding: Encoding = TC358743_UYVY) -> None:
        """Upload a captured UYVY buffer (H, W*2) and convert it to RGB on the GPU into the
        frame texture (`device.gl.uyvy`, byte for byte `decode_uyvy(buf, encoding)`), where
        the preprocess pass reads it as it reads an uploaded RGBA frame."""
        buf = check_uyvy(buf)
        conv = self._uyvy.get(encoding)
        if conv is None:
            conv = UYVYConverter(encoding, self.context, self._dialect.version)
            self._uyvy[encoding] = conv
        gl = self.gl
        h, w = buf.shape[0], buf.shape[1] // 2
        tex = self.textures["frame"]
        if self._frame_size != (h, w, 4):
            gl.glBindTexture(gl.GL_TEXTURE_2D, tex)
            gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA, w, h, 0, gl.GL_RGBA,
                            gl.GL_UNSIGNED_BYTE, None)
            self._frame_size = (h, w, 4)
        conv.convert(buf, target=tex)

    def push_uyvy(self, buf: np.ndarray, encoding: Encoding = TC358743_UYVY,
                  crop: CropWindow | None = None) -> np.ndarray:
        """`push_frame` of a captured UYVY buffer, converted to RGB on the GPU."""
        self.upload_uyvy(buf, encoding)
        self.preprocess(crop)
        self.run_layers()
        return self.read_features()

    def takes_crop(self, crop: CropWindow, frame_height: int, frame_width: int) -> bool:
        """Whether the preprocess pass can read ``crop`` of a frame this size (an area filter
        reads at most the taps per axis it was compiled for)."""
        if self.preprocess_config.filter != "area":
            return True
        window = self.preprocess_config.window(frame_height, frame_width, crop)
        return fits_taps(window, self.spec.height, self.spec.width, self._taps)

    def preprocess(self, crop: CropWindow | None) -> None:
        """Run the preprocess pass from the uploaded frame into the stack (ring advance).

        `crop` is the device's window of the frame (the whole frame by default); the bundle's
        task crop, if any, is placed inside it (`shaders.preprocess.Preprocess.window`).
        """
        gl = self.gl
        h, w, _ = self._frame_size
        crop = self.preprocess_config.window(h, w, crop)
        if self.preprocess_config.filter == "area":
            check_taps(crop, self.spec.height, self.spec.width, self._taps)
        p = self._preprocess
        self.bind_quad()
        gl.glUseProgram(p.program)
        gl.glUniform2f(self._u_src_size, float(w), float(h))
        gl.glUniform4f(self._u_crop, float(crop.x), float(crop.y), float(crop.width),
                       float(crop.height))
        frame_tex = [self.textures["frame"]]
        s = self.spec.frame_stack
        if not self._filled:
            for name in self._stack_names:  # the first frame fills the whole stack
                self._draw(_Pass(p.name, p.program, self.fbos[name], p.viewport, []), frame_tex)
            self._ring = list(range(s))
            self._filled = True
            return
        oldest = self._ring[0]
        self._ring = self._ring[1:] + [oldest]
        target = self.fbos[self._stack_names[oldest]]
        self._draw(_Pass(p.name, p.program, target, p.viewport, []), frame_tex)

    def push_frame(self, frame: np.ndarray, crop: CropWindow | None = None) -> np.ndarray:
        """Upload one captured frame, preprocess it into the stack and encode the stack."""
        self.upload_frame(frame)
        self.preprocess(crop)
        self.run_layers()
        return self.read_features()

    def read_stack_frame(self, index: int) -> np.ndarray:
        """The preprocessed RGBA frame `index` of the stack (0 = oldest), for parity checks."""
        gl = self.gl
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER,
                             self.fbos[self._stack_names[self._ring[index]]])
        out = np.empty((self.spec.height, self.spec.width, 4), dtype=np.uint8)
        gl.glReadPixels(0, 0, self.spec.width, self.spec.height, gl.GL_RGBA,
                        gl.GL_UNSIGNED_BYTE, out)
        return out

    def gl_objects(self) -> dict[str, int]:
        """The live GL objects of each kind in this executor's context, asked of the driver
        (`device.gl.objects.count_gl_objects`): constant while it runs, since everything is
        made at setup (and one conversion pass per UYVY encoding met)."""
        known = [*self.textures.values(), *self.fbos.values(),
                 *(p.program for p in self.passes), getattr(self, "_vertex", 0) or 0,
                 getattr(self, "_vbo", 0) or 0]
        return count_gl_objects(self.gl, max(known, default=0))

    def close(self) -> None:
        if getattr(self, "context", None) is None:
            return
        gl = self.gl
        for conv in getattr(self, "_uyvy", {}).values():
            conv.close()
        for p in self.passes:
            gl.glDeleteProgram(p.program)
        if getattr(self, "_vertex", None):
            gl.glDeleteShader(self._vertex)
        if self.fbos:
            gl.glDeleteFramebuffers(len(self.fbos), list(self.fbos.values()))
        if self.textures:
            gl.glDeleteTextures(len(self.textures), list(self.textures.values()))
        if getattr(self, "_vbo", None):
            gl.glDeleteBuffers(1, [self._vbo])
        if self._own_context:
            self.context.close()
        self.context = None

    def __enter__(self) -> GLExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
