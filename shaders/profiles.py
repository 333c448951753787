"""Device profiles: what one fragment-shader pass may use on each target GPU.

A profile is the budget the MiniConv compiler checks every layer against. The figures for the
Pi Zero 2 W are the ones its VideoCore IV GLES 2.0 driver imposes in deployment: eight bound
textures and a 64-sample budget per pass, RGBA8 render targets only.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DeviceProfile:
    """Limits and shader dialect of one GPU target."""

    name: str
    glsl_version: str  # "100" (GLSL ES 1.00) or "300 es" (GLSL ES 3.00)
    gles_major: int  # GLES context major version the device executor asks EGL for
    max_textures: int  # bound textures per pass
    max_samples: int  # texture samples per pass
    max_texture_size: int  # texels per side of any texture
    render_target: str  # storage format of every intermediate texture
    macs_per_second: float  # assumed sustained multiply-add rate, for the cost model only
    pass_overhead_s: float  # assumed fixed cost per pass (state change + draw), cost model only
    description: str
    # What the device runtime checks GL against (device.gl.renderer); GL itself is not used here.
    gpu_renderers: tuple[str, ...] = ()  # GL_RENDERER/GL_VENDOR families of the GPU; (): any
    board_models: tuple[str, ...] = ()  # device-tree model names of the board it is for
    egl_platform: str = "surfaceless"  # EGL platform the board's driver offers first

    @property
    def is_gles3(self) -> bool:
        return self.gles_major >= 3


PROFILES: dict[str, DeviceProfile] = {
    "pi-zero-2w": DeviceProfile(
        name="pi-zero-2w",
        glsl_version="100",
        gles_major=2,
        max_textures=8,
        max_samples=64,
        max_texture_size=2048,
        render_target="RGBA8",
        # The published figure for a GLES 2.0 CNN on a Pi Zero W's VideoCore IV.
        macs_per_second=670e6,
        pass_overhead_s=0.5e-3,
        description="Raspberry Pi Zero 2 W, VideoCore IV, GLES 2.0",
        gpu_renderers=("VC4", "V3D"),  # Mesa's vc4 ("VC4 V3D 2.1") and v3d (Pi 4/5) drivers
        board_models=("Raspberry Pi",),
    ),
    "jetson-nano": DeviceProfile(
        name="jetson-nano",
        glsl_version="300 es",
        gles_major=3,
        max_textures=16,
        max_samples=256,
        max_texture_size=16384,
        render_target="RGBA8",
        macs_per_second=50e9,
        pass_overhead_s=0.05e-3,
        description="NVIDIA Jetson Nano, Maxwell GPU, GLES 3.2 driver",
        gpu_renderers=("NVIDIA", "Tegra"),  # L4T: "NVIDIA Tegra X1 (nvgpu)/integrated"
        board_models=("NVIDIA Jetson",),
        egl_platform="device",  # NVIDIA's EGL: EGL_EXT_platform_device, no Mesa surfaceless
    ),
    "llvmpipe": DeviceProfile(
        name="llvmpipe",
        glsl_version="100",
        gles_major=2,
        max_textures=16,
        max_samples=1024,
        max_texture_size=16384,
        render_target="RGBA8",
        macs_per_second=2e9,
        pass_overhead_s=0.1e-3,
        description="Mesa llvmpipe (software rasterizer), what CI runs",
    ),
}


def get_profile(name: str) -> DeviceProfile:
    """Return the profile called `name`, or raise a ValueError listing the known ones."""
    try:
        return PROFILES[name]
    except KeyError:
        known = ", ".join(sorted(PROFILES))
        raise ValueError(f"profile {name!r} is unknown; known profiles: {known}") from None
