"""Is GL rendering on the GPU the bundle was compiled for? The check `[encoder] renderer` asks.

A bundle's profile (`shaders.profiles`) names the renderer family its GPU's driver reports
(``gpu_renderers``: "VC4"/"V3D" for the Pi's Mesa driver, "NVIDIA"/"Tegra" for L4T's) and the
board it runs on (``board_models``, read from the device tree). When the GPU driver is not
loaded, Mesa quietly renders with llvmpipe on the CPU: every frame is then many times slower
and every deadline is missed, with nothing in the logs to say why. The check turns that into
one line at start-up:

- ``"gpu"``: a software renderer (llvmpipe, softpipe, swrast, SwiftShader) is refused; a GPU of
  another family than the profile's is logged as a warning (the profile's budgets and the cost
  model were made for another GPU) and runs.
- ``"any"``: any renderer runs; the renderer is logged.
- ``"auto"`` (the device.toml default): ``"gpu"`` on the profile's own board (a Raspberry Pi
  for pi-zero-2w, a Jetson for jetson-nano, by ``/proc/device-tree/model``), ``"any"``
  elsewhere: a laptop or CI emulates a device on llvmpipe, a flashed card never does silently.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Protocol

from shaders.profiles import PROFILES, DeviceProfile

log = logging.getLogger(__name__)

#: The values of ``[encoder] renderer``.
RENDERER_CHECKS = ("auto", "gpu", "any")
#: GL_RENDERER substrings (lower case) of the software rasterizers.
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software rasterizer", "swiftshader")
#: Where Linux shows the board's name (NUL-terminated), on boards with a device tree.
BOARD_MODEL_PATH = Path("/proc/device-tree/model")


class RendererRefused(RuntimeError):
    """The GL renderer is not one the bundle's profile may run on; the message is one line."""


class GLVersionRefused(RendererRefused):
    """The device's EGL gives no context of the GLES version the bundle was compiled for (a
    jetson-nano bundle, GLSL ES 3.00, on a Pi's GLES 2.0 driver); the message is one line."""


def gles_refusal(profile_name: str, needed: int, why: str) -> str:
    """The one line a `GLVersionRefused` says: the bundle's profile, the GLES it needs, why
    this device cannot give it, and the profiles that would run here."""
    profile = PROFILES.get(profile_name)
    what = f" ({profile.description})" if profile else ""
    fits = ", ".join(n for n, p in PROFILES.items() if p.gles_major < needed)
    return (f"bundle profile = {profile_name!r}{what} needs a GLES {needed} context, which this "
            f"device's EGL does not give ({why}); export the run with --profile {fits}")


class GLStrings(Protocol):
    """What the check reads of a context (an `device.gl.egl.EGLContext`)."""

    renderer: str
    vendor: str
    version: str
    platform: str


def is_software(renderer: str) -> bool:
    """True for a CPU rasterizer's GL_RENDERER ("llvmpipe (LLVM 15.0.6, 256 bits)")."""
    low = renderer.lower()
    return any(name in low for name in SOFTWARE_RENDERERS)


def matches_profile(renderer: str, vendor: str, profile: DeviceProfile) -> bool:
    """True when GL_RENDERER or GL_VENDOR names one of the profile's GPU families (a profile
    without any, the llvmpipe one, matches every renderer)."""
    if not profile.gpu_renderers:
        return True
    text = f"{renderer} {vendor}".lower()
    return any(family.lower() in text for family in profile.gpu_renderers)


def board_model(path: Path = BOARD_MODEL_PATH) -> str | None:
    """The device tree's model ("Raspberry Pi Zero 2 W Rev 1.0"), None without one."""
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    return raw.split(b"\0", 1)[0].decode(errors="replace").strip() or None


def effective_check(mode: str, profile: DeviceProfile, model: str | None) -> str:
    """``"gpu"`` or ``"any"``: what `mode` means for `profile` on a board called `model`."""
    if mode not in RENDERER_CHECKS:
        raise ValueError(f"renderer = {mode!r}: must be one of {', '.join(RENDERER_CHECKS)}")
    if mode != "auto":
        return mode
    if model and any(board.lower() in model.lower() for board in profile.board_models):
        return "gpu"
    return "any"


def check_renderer(context: GLStrings, profile_name: str, mode: str = "any",
                   model_path: Path | None = None) -> str:
    """Check the context's renderer against the bundle's profile under `mode` (`auto`, `gpu`,
    `any`); returns the check applied ("gpu" or "any"). `model_path` is the device-tree model
    file "auto" reads (`BOARD_MODEL_PATH` when None).

    RendererRefused names the profile, the renderer found, the EGL platform and how to
    override, in one line."""
    profile = PROFILES.get(profile_name)
    if profile is None:
        if mode not in RENDERER_CHECKS:
            raise ValueError(f"renderer = {mode!r}: must be one of {', '.join(RENDERER_CHECKS)}")
        log.info("bundle profile %r is not a known one; the renderer (%s) is not checked",
                 profile_name, context.renderer)
        return "any"
    model = board_model(model_path or BOARD_MODEL_PATH) if mode == "auto" else None
    check = effective_check(mode, profile, model)
    found = f"{context.renderer} ({context.vendor}, EGL {context.platform})"
    if check == "gpu" and is_software(context.renderer):
        asked = f'[encoder] renderer = "{mode}"' + (f" on {model}" if mode == "auto" else "")
        gpu = (f"is for the {'/'.join(profile.gpu_renderers)} GPU" if profile.gpu_renderers
               else "wants a hardware renderer")
        raise RendererRefused(
            f"{asked}: bundle profile {profile.name} {gpu} but GL renders with {found}, a "
            f"software renderer; load the GPU driver (docs/gpu.md), or set [encoder] renderer "
            f"= \"any\" in device.toml to run on the CPU anyway")
    if not matches_profile(context.renderer, context.vendor, profile):
        level = logging.WARNING if check == "gpu" else logging.INFO
        log.log(level, "bundle profile %s is for %s; GL renders with %s (its budgets and cost "
                "model were made for another GPU)", profile.name,
                "/".join(profile.gpu_renderers), found)
    else:
        log.info("GL renderer %s for bundle profile %s", found, profile.name)
    return check
