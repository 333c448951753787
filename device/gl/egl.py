"""A headless EGL context with no display: surfaceless on Mesa, a device display or a pbuffer
where that is what the board's driver offers (NVIDIA's EGL on a Jetson).
"""

from __future__ import annotations

import ctypes
import logging
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

log = logging.getLogger(__name__)

EGL_PACKAGES = "libegl1 libgles2 libegl-mesa0 libgl1-mesa-dri (Debian/Raspberry Pi OS)"
EGL_PLATFORM_SURFACELESS_MESA = 0x31DD
EGL_PLATFORM_DEVICE_EXT = 0x313F


class EGLUnavailable(RuntimeError):
    """No usable EGL/GLES on this machine."""


def _short(exc: BaseException) -> str:
    """First line of an exception (PyOpenGL's GLError spans many lines)."""
    first = (str(exc).strip().splitlines() or [""])[0].rstrip(" ,(")
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def _load_egl():
    try:
        from OpenGL import EGL
    except Exception as exc:  # ImportError, or PyOpenGL failing to find libEGL
        raise EGLUnavailable(f"EGL is not available ({_short(exc)}); install {EGL_PACKAGES}") \
            from None
    # PyOpenGL's EGL wrappers need error checking on at import; GL calls are checked explicitly.
    import OpenGL

    OpenGL.ERROR_CHECKING = False
    return EGL


def _client_extensions(EGL) -> set[str]:
    raw = EGL.eglQueryString(EGL.EGL_NO_DISPLAY, EGL.EGL_EXTENSIONS)
    return set(raw.decode().split()) if raw else set()


class EGLContext:
    """A current GLES context (2 or 3) with no window; `close()` releases it."""

    def __init__(self, gles_major: int = 2) -> None:
        if gles_major not in (2, 3):
            raise ValueError(f"gles_major = {gles_major}: must be 2 or 3")
        EGL = _load_egl()
        self._egl = EGL
        self.gles_major = gles_major
        self.surface = EGL.EGL_NO_SURFACE
        try:
            self.display, self.platform = self._open_display(EGL)
        except Exception as exc:
            if isinstance(exc, EGLUnavailable):
                raise
            raise EGLUnavailable(f"EGL is not available ({_short(exc)}); install "
                                 f"{EGL_PACKAGES}") from None
        major, minor = EGL.EGLint(), EGL.EGLint()
        try:
            ok = EGL.eglInitialize(self.display, ctypes.pointer(major), ctypes.pointer(minor))
        except Exception as exc:
            ok, reason = False, _short(exc)
        else:
            reason = "no driver answered"
        if not ok:
            raise EGLUnavailable(f"eglInitialize failed ({reason}); install {EGL_PACKAGES}")
        self.egl_version = (major.value, minor.value)
        EGL.eglBindAPI(EGL.EGL_OPENGL_ES_API)
        config = self._choose_config(EGL)
        attribs = (EGL.EGLint * 3)(EGL.EGL_CONTEXT_CLIENT_VERSION, gles_major, EGL.EGL_NONE)
        self.context = EGL.eglCreateContext(self.display, config, EGL.EGL_NO_CONTEXT, attribs)
        if not self.context:
            raise EGLUnavailable(f"could not create a GLES {gles_major} context "
                                 f"(EGL error 0x{EGL.eglGetError():x})")
        extensions = (EGL.eglQueryString(self.display, EGL.EGL_EXTENSIONS) or b"").decode()
        if "EGL_KHR_surfaceless_context" not in extensions.split():
            pb = (EGL.EGLint * 5)(EGL.EGL_WIDTH, 1, EGL.EGL_HEIGHT, 1, EGL.EGL_NONE)
            self.surface = EGL.eglCreatePbufferSurface(self.display, config, pb)
        self.make_current()
        from OpenGL import GLES2 as gl

        def text(name: int) -> str:
            value = gl.glGetString(name)
            return ctypes.cast(value, ctypes.c_char_p).value.decode() if value else "?"

        self.renderer = text(gl.GL_RENDERER)
        self.version = text(gl.GL_VERSION)
        self.glsl_version = text(gl.GL_SHADING_LANGUAGE_VERSION)
        log.debug("EGL %s via %s: %s / %s", self.egl_version, self.platform, self.renderer,
                  self.version)

    def make_current(self) -> None:
        """Make this context current on the calling thread (again, after another context's
        close left none current)."""
        from OpenGL import EGL

        if not EGL.eglMakeCurrent(self.display, self.surface, self.surface, self.context):
            raise EGLUnavailable(f"eglMakeCurrent failed (EGL error 0x{EGL.eglGetError():x})")

    @staticmethod
    def _open_display(EGL):
        client = _client_extensions(EGL)
        if "EGL_EXT_platform_base" in client:
            from OpenGL.EGL.EXT.platform_base import eglGetPlatformDisplayEXT

            if "EGL_MESA_platform_surfaceless" in client:
                dpy = eglGetPlatformDisplayEXT(EGL_PLATFORM_SURFACELESS_MESA,
                                               EGL.EGL_DEFAULT_DISPLAY, None)
                if dpy:
                    return dpy, "surfaceless"
            if "EGL_EXT_platform_device" in client:
                from OpenGL.EGL.EXT.device_enumeration import eglQueryDevicesEXT

                devices = (ctypes.c_void_p * 4)()
                count = EGL.EGLint()
                if eglQueryDevicesEXT(4, devices, ctypes.pointer(count)) and count.value:
                    dpy = eglGetPlatformDisplayEXT(EGL_PLATFORM_DEVICE_EXT, devices[0], None)
                    if dpy:
                        return dpy, "device"
        dpy = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        if not dpy:
            raise EGLUnavailable(f"no EGL display; install {EGL_PACKAGES}")
        return dpy, "default"

    def _choose_config(self, EGL):
        bit = EGL.EGL_OPENGL_ES2_BIT if self.gles_major == 2 else 0x40  # EGL_OPENGL_ES3_BIT
        attribs = (EGL.EGLint * 7)(EGL.EGL_RENDERABLE_TYPE, bit, EGL.EGL_SURFACE_TYPE,
                                   EGL.EGL_PBUFFER_BIT, EGL.EGL_NONE, 0, 0)
        config, count = EGL.EGLConfig(), EGL.EGLint()
        if EGL.eglChooseConfig(self.display, attribs, ctypes.pointer(config), 1,
                               ctypes.pointer(count)) and count.value:
            return config
        return EGL.EGLConfig()  # EGL_NO_CONFIG (EGL_KHR_no_config_context), as surfaceless Mesa

    def describe(self) -> str:
        return f"{self.renderer} | {self.version} | EGL {self.platform}"

    def close(self) -> None:
        EGL = self._egl
        if self.context:
            EGL.eglMakeCurrent(self.display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                               EGL.EGL_NO_CONTEXT)
            if self.surface:
                EGL.eglDestroySurface(self.display, self.surface)
            EGL.eglDestroyContext(self.display, self.context)
            self.context = None
