"""A headless EGL context with no display: surfaceless on Mesa, a device display or a pbuffer
where that is what the board's driver offers (NVIDIA's EGL on a Jetson).

The EGL platform is chosen in this order:

- ``EGLContext(platform=...)`` when given ("surfaceless", "device" or "default");
- else ``EGL_PLATFORM`` when it is "surfaceless" or "device" (Mesa's own variable; any other
  value, "x11" or "wayland", is left to the default display, which Mesa resolves with it);
- else the bundle profile's platform first (``DeviceProfile.egl_platform``: "device" for the
  Jetson, whose NVIDIA EGL offers ``EGL_EXT_platform_device``; "surfaceless" for Mesa boards),
  then the others, then ``eglGetDisplay(EGL_DEFAULT_DISPLAY)``.

A platform that was asked for by name and is missing fails with one line naming the extension
the EGL lacks. On the device platform a GPU device is taken before Mesa's software device
(``EGL_MESA_device_software``), which is used only when it is the only one.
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
#: The platforms `EGLContext` can open by name ("auto": in the order the module doc gives).
PLATFORMS = ("auto", "surfaceless", "device", "default")
_MAX_DEVICES = 16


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
    """The client extensions (EGL 1.5 / EGL_EXT_client_extensions); none on an older EGL."""
    try:
        raw = EGL.eglQueryString(EGL.EGL_NO_DISPLAY, EGL.EGL_EXTENSIONS)
    except Exception:  # EGL_BAD_DISPLAY where client extensions are not supported
        return set()
    return set(raw.decode().split()) if raw else set()


def platform_order(platform: str | None = None, prefer: str = "surfaceless") -> tuple[str, ...]:
    """The EGL platforms to try, in order, for `platform` (None or "auto": ``EGL_PLATFORM``
    if it names "surfaceless" or "device", else `prefer` first, then the rest, then the
    default display). A platform named explicitly, or by ``EGL_PLATFORM``, is tried alone."""
    if platform is None or platform == "auto":
        env = os.environ.get("EGL_PLATFORM", "").strip().lower()
        if env in ("surfaceless", "device"):
            return (env,)
        if prefer not in ("surfaceless", "device"):
            raise ValueError(f"prefer = {prefer!r}: must be 'surfaceless' or 'device'")
        other = "device" if prefer == "surfaceless" else "surfaceless"
        return (prefer, other, "default")
    if platform not in PLATFORMS:
        raise ValueError(f"platform = {platform!r}: must be one of {', '.join(PLATFORMS)}")
    return (platform,)


def _device_extensions(device) -> set[str]:
    """A device's extension string (EGL_EXT_device_query), empty where it cannot be read."""
    try:
        from OpenGL import EGL
        from OpenGL.EGL.EXT.device_query import eglQueryDeviceStringEXT

        raw = eglQueryDeviceStringEXT(device, EGL.EGL_EXTENSIONS)
    except Exception:  # no EGL_EXT_device_query, or the driver refused the query
        return set()
    return set(raw.decode().split()) if raw else set()


def _initialize(EGL, dpy) -> tuple[int, int] | str:
    """eglInitialize `dpy`: its EGL version, or a one-line reason it failed (a str)."""
    major, minor = EGL.EGLint(), EGL.EGLint()
    try:
        ok = EGL.eglInitialize(dpy, ctypes.pointer(major), ctypes.pointer(minor))
    except Exception as exc:
        return f"eglInitialize failed ({_short(exc)})"
    return (major.value, minor.value) if ok else "eglInitialize failed (no driver answered)"


def _platform_displays(EGL, name: str, client: set[str]) -> list | str:
    """The candidate displays of platform `name`, best first, or a one-line reason it has
    none (a str)."""
    if name == "default":
        dpy = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        return [dpy] if dpy else "eglGetDisplay(EGL_DEFAULT_DISPLAY) gave no display"
    need = ["EGL_EXT_platform_base"]
    need += (["EGL_MESA_platform_surfaceless"] if name == "surfaceless" else
             ["EGL_EXT_platform_device", "EGL_EXT_device_enumeration"])
    missing = [ext for ext in need if ext not in client]
    if missing:
        return f"this EGL has no {' or '.join(missing)}"
    from OpenGL.EGL.EXT.platform_base import eglGetPlatformDisplayEXT

    if name == "surfaceless":
        dpy = eglGetPlatformDisplayEXT(EGL_PLATFORM_SURFACELESS_MESA, EGL.EGL_DEFAULT_DISPLAY,
                                       None)
        return [dpy] if dpy else "eglGetPlatformDisplayEXT(SURFACELESS) gave no display"
    from OpenGL.EGL.EXT.device_enumeration import eglQueryDevicesEXT

    devices = (EGL.EGLDeviceEXT * _MAX_DEVICES)()
    count = EGL.EGLint()
    if not eglQueryDevicesEXT(_MAX_DEVICES, devices, ctypes.pointer(count)) or not count.value:
        return "eglQueryDevicesEXT found no EGL device"
    found = [devices[i] for i in range(count.value)]
    # A GPU first; Mesa's software device (llvmpipe) only when it is all there is.
    found.sort(key=lambda d: "EGL_MESA_device_software" in _device_extensions(d))
    displays = [eglGetPlatformDisplayEXT(EGL_PLATFORM_DEVICE_EXT, d, None) for d in found]
    return [d for d in displays if d] or f"none of the {count.value} EGL devices gave a display"


def open_display(EGL, order: tuple[str, ...], client: set[str] | None = None,
                 asked: str = "platform="):
    """The first display of the platforms in `order` that initializes:
    (display, platform name, EGL version).

    `client` is the client extension string's set (queried when None); `asked` says where a
    single platform was named ("EGL_PLATFORM=device"). Where nothing opens, EGLUnavailable
    says in one line why each platform gave none."""
    client = _client_extensions(EGL) if client is None else client
    reasons = []
    for name in order:
        try:
            result = _platform_displays(EGL, name, client)
        except Exception as exc:  # PyOpenGL raises EGLError where a driver refuses a call
            result = _short(exc)
        if not isinstance(result, str):
            for dpy in result:
                version = _initialize(EGL, dpy)
                if not isinstance(version, str):
                    return dpy, name, version
            result = version
        log.debug("EGL platform %s: %s", name, result)
        reasons.append(f"{name}: {result}")
    if len(order) == 1 and order[0] != "default":
        other = "surfaceless" if order[0] == "device" else "device"
        raise EGLUnavailable(f"EGL platform {order[0]} ({asked}) cannot be opened: "
                             f"{reasons[0].split(': ', 1)[1]}; unset EGL_PLATFORM to let "
                             f"pinfactory choose, or ask for {other} (a machine with no EGL "
                             f"driver needs {EGL_PACKAGES})")
    raise EGLUnavailable(f"no EGL display ({'; '.join(reasons)}); install {EGL_PACKAGES}")


class EGLContext:
    """A current GLES context (2 or 3) with no window; `close()` releases it.

    `platform` names the EGL platform ("surfaceless", "device", "default"; None or "auto":
    ``EGL_PLATFORM``, else `prefer` first, see the module doc). After it is made current,
    `renderer`, `vendor`, `version` and `glsl_version` hold the driver's GL strings.
    """

    def __init__(self, gles_major: int = 2, platform: str | None = None,
                 prefer: str = "surfaceless") -> None:
        if gles_major not in (2, 3):
            raise ValueError(f"gles_major = {gles_major}: must be 2 or 3")
        order = platform_order(platform, prefer)
        EGL = _load_egl()
        self._egl = EGL
        self.gles_major = gles_major
        self.surface = EGL.EGL_NO_SURFACE
        self.context = None
        asked = (f"platform={platform!r}" if platform not in (None, "auto")
                 else f"EGL_PLATFORM={os.environ.get('EGL_PLATFORM', '')}")
        try:
            self.display, self.platform, self.egl_version = open_display(EGL, order,
                                                                          asked=asked)
        except Exception as exc:
            if isinstance(exc, EGLUnavailable):
                raise
            raise EGLUnavailable(f"EGL is not available ({_short(exc)}); install "
                                 f"{EGL_PACKAGES}") from None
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
        self.vendor = text(gl.GL_VENDOR)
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
