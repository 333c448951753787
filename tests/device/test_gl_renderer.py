"""The GL renderer checked against the bundle's profile, and the EGL platform chosen, on the
machine's real EGL (Mesa llvmpipe in CI: a software renderer, which is what a GPU profile must
refuse under `[encoder] renderer = "gpu"`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from device.command_line import main
from device.config import EncoderSection, load_device_config
from device.gl import renderer as renderer_mod
from device.gl.egl import (
    EGLContext,
    EGLUnavailable,
    _client_extensions,
    _load_egl,
    open_display,
    platform_order,
)
from device.gl.executor import GLExecutor
from device.gl.renderer import (
    GLVersionRefused,
    RendererRefused,
    board_model,
    check_renderer,
    effective_check,
    is_software,
    matches_profile,
)
from device.schema import ConfigError
from shaders.bundle import Bundle
from shaders.compiler import compile_encoder
from shaders.profiles import get_profile
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights

SPEC = get_preset("miniconv-4")
WEIGHTS = random_weights(SPEC, np.random.default_rng(3))
PI_MODEL = b"Raspberry Pi Zero 2 W Rev 1.0\x00"
JETSON_MODEL = b"NVIDIA Jetson Nano Developer Kit\x00"


@pytest.fixture(scope="module")
def bundles() -> dict[str, Bundle]:
    """The same encoder compiled for each profile."""
    return {name: compile_encoder(SPEC, WEIGHTS, name)
            for name in ("pi-zero-2w", "jetson-nano", "llvmpipe")}


def _model_file(tmp_path: Path, content: bytes, name: str = "model") -> Path:
    """A device-tree model file as the kernel writes it (NUL-terminated)."""
    path = tmp_path / name
    path.write_bytes(content)
    return path


def _encode(executor: GLExecutor) -> tuple[np.ndarray, np.ndarray]:
    """One random observation through `executor` and through the numpy reference."""
    obs = np.random.default_rng(0).integers(0, 256, (SPEC.height, SPEC.width,
                                                     3 * SPEC.frame_stack), np.uint8)
    return executor.encode_stack(obs), NumpyExecutor(SPEC, WEIGHTS).encode_stack(obs)


# --- the renderer strings ------------------------------------------------------------------
def test_this_machine_renders_in_software(egl_context):
    """The premise of the refusal tests below: CI's Mesa renders with llvmpipe."""
    assert is_software(egl_context.renderer), egl_context.renderer
    assert egl_context.vendor and egl_context.vendor != "?"
    assert egl_context.version.startswith("OpenGL ES")


@pytest.mark.parametrize("renderer, software", [
    ("llvmpipe (LLVM 15.0.6, 256 bits)", True),
    ("softpipe", True),
    ("Software Rasterizer", True),
    ("Google SwiftShader", True),
    ("VC4 V3D 2.1", False),
    ("V3D 4.2", False),
    ("NVIDIA Tegra X1 (nvgpu)/integrated", False),
])
def test_software_renderers_are_told_from_gpus(renderer, software):
    assert is_software(renderer) is software


def test_each_gpu_profile_names_its_renderer_family():
    pi, jetson, soft = (get_profile(n) for n in ("pi-zero-2w", "jetson-nano", "llvmpipe"))
    assert matches_profile("VC4 V3D 2.1", "Broadcom", pi)
    assert matches_profile("V3D 4.2", "Broadcom", pi)
    assert not matches_profile("NVIDIA Tegra X1 (nvgpu)/integrated", "NVIDIA Corporation", pi)
    assert matches_profile("NVIDIA Tegra X1 (nvgpu)/integrated", "NVIDIA Corporation", jetson)
    assert not matches_profile("llvmpipe (LLVM 15.0.6, 256 bits)", "Mesa", jetson)
    assert matches_profile("llvmpipe (LLVM 15.0.6, 256 bits)", "Mesa", soft)  # any renderer


def test_auto_is_gpu_only_on_the_profiles_own_board():
    pi, jetson, soft = (get_profile(n) for n in ("pi-zero-2w", "jetson-nano", "llvmpipe"))
    assert effective_check("auto", pi, "Raspberry Pi Zero 2 W Rev 1.0") == "gpu"
    assert effective_check("auto", pi, "Raspberry Pi 4 Model B Rev 1.4") == "gpu"
    assert effective_check("auto", jetson, "NVIDIA Jetson Nano Developer Kit") == "gpu"
    assert effective_check("auto", jetson, "Raspberry Pi Zero 2 W Rev 1.0") == "any"
    assert effective_check("auto", pi, "linux,dummy-virt") == "any"  # the QEMU image check
    assert effective_check("auto", pi, None) == "any"  # x86: no device tree
    assert effective_check("auto", soft, "Raspberry Pi Zero 2 W Rev 1.0") == "any"
    assert effective_check("gpu", pi, None) == "gpu" and effective_check("any", pi, "x") == "any"
    with pytest.raises(ValueError, match="renderer = 'cpu': must be one of auto, gpu, any"):
        effective_check("cpu", pi, None)


def test_board_model_reads_the_device_tree_string(tmp_path):
    assert board_model(_model_file(tmp_path, PI_MODEL)) == "Raspberry Pi Zero 2 W Rev 1.0"
    assert board_model(tmp_path / "absent") is None


# --- the check on the real context ---------------------------------------------------------
def test_gpu_check_refuses_a_pi_bundle_on_llvmpipe_in_one_line(egl_context, bundles):
    with pytest.raises(RendererRefused) as info:
        GLExecutor(bundles["pi-zero-2w"], context=egl_context, renderer="gpu")
    line = str(info.value)
    assert "\n" not in line
    assert "bundle profile pi-zero-2w is for the VC4/V3D GPU" in line
    assert egl_context.renderer in line and "EGL surfaceless" in line
    assert 'set [encoder] renderer = "any" in device.toml' in line
    # A given context is the caller's: the refusal leaves it usable.
    with GLExecutor(bundles["pi-zero-2w"], context=egl_context) as gl:
        ours, ref = _encode(gl)
    assert np.abs(ours.astype(int) - ref).max() <= 1


def test_gpu_check_refuses_a_jetson_bundle_on_llvmpipe(bundles):
    with pytest.raises(RendererRefused, match=r"jetson-nano is for the NVIDIA/Tegra GPU but GL "
                                              r"renders with llvmpipe"):
        GLExecutor(bundles["jetson-nano"], renderer="gpu")


def test_any_runs_a_gpu_profile_on_llvmpipe_and_encodes_as_the_reference(egl_context, bundles):
    with GLExecutor(bundles["pi-zero-2w"], context=egl_context, renderer="any") as gl:
        assert gl.renderer_check == "any"
        ours, ref = _encode(gl)
    assert ours.shape == ref.shape and np.abs(ours.astype(int) - ref).max() <= 1


def test_auto_refuses_llvmpipe_on_a_raspberry_pi_and_runs_it_elsewhere(egl_context, bundles,
                                                                       tmp_path, monkeypatch):
    pi_model = _model_file(tmp_path, PI_MODEL)
    with pytest.raises(RendererRefused, match=r'renderer = "auto" on Raspberry Pi Zero 2 W '
                                              r'Rev 1\.0: bundle profile pi-zero-2w'):
        check_renderer(egl_context, "pi-zero-2w", "auto", model_path=pi_model)
    # The llvmpipe profile is a software one: it runs on a Pi's CPU under "auto".
    assert check_renderer(egl_context, "llvmpipe", "auto", model_path=pi_model) == "any"
    # A Jetson bundle on a Pi is not the Jetson's board, so "auto" does not hold it to a GPU.
    assert check_renderer(egl_context, "jetson-nano", "auto", model_path=pi_model) == "any"
    # CI and laptops: no device tree, so the demo's pi-zero-2w bundles run on llvmpipe.
    monkeypatch.setattr(renderer_mod, "BOARD_MODEL_PATH", tmp_path / "absent")
    with GLExecutor(bundles["pi-zero-2w"], context=egl_context, renderer="auto") as gl:
        assert gl.renderer_check == "any"
    monkeypatch.setattr(renderer_mod, "BOARD_MODEL_PATH", pi_model)
    with pytest.raises(RendererRefused):
        GLExecutor(bundles["pi-zero-2w"], renderer="auto")  # its own context, closed again
    jetson_model = _model_file(tmp_path, JETSON_MODEL, "jetson")
    with pytest.raises(RendererRefused, match="jetson-nano"):
        check_renderer(egl_context, "jetson-nano", "auto", model_path=jetson_model)


def test_a_bad_check_name_is_refused_before_a_context_is_made(bundles):
    with pytest.raises(ValueError, match="renderer = 'strict': must be one of auto, gpu, any"):
        GLExecutor(bundles["pi-zero-2w"], renderer="strict")


# --- the EGL platform ----------------------------------------------------------------------
def test_the_device_platform_opens_mesas_software_device_for_real():
    ctx = EGLContext(gles_major=2, platform="device")
    try:
        assert ctx.platform == "device" and is_software(ctx.renderer)
        assert ctx.egl_version >= (1, 4)
    finally:
        ctx.close()


def test_egl_platform_device_in_the_environment_selects_the_device_platform(monkeypatch,
                                                                            bundles):
    monkeypatch.setenv("EGL_PLATFORM", "device")
    assert platform_order() == ("device",)
    with GLExecutor(bundles["pi-zero-2w"]) as gl:
        assert gl.context.platform == "device"
        ours, ref = _encode(gl)
    assert np.abs(ours.astype(int) - ref).max() <= 1


def test_a_jetson_bundle_prefers_the_device_platform(monkeypatch, bundles):
    """NVIDIA's EGL on L4T offers EGL_EXT_platform_device; with EGL_PLATFORM unset a
    jetson-nano bundle asks for it first (here Mesa's software device answers)."""
    monkeypatch.delenv("EGL_PLATFORM", raising=False)
    assert platform_order(prefer="device") == ("device", "surfaceless", "default")
    assert platform_order() == ("surfaceless", "device", "default")
    with GLExecutor(bundles["jetson-nano"]) as gl:
        assert gl.context.platform == "device" and gl.context.gles_major == 3
    with GLExecutor(bundles["pi-zero-2w"]) as gl:
        assert gl.context.platform == "surfaceless"


def test_a_named_platform_the_egl_lacks_fails_in_one_line(monkeypatch):
    EGL = _load_egl()
    client = _client_extensions(EGL) - {"EGL_EXT_platform_device"}
    with pytest.raises(EGLUnavailable) as info:
        open_display(EGL, ("device",), client, asked="EGL_PLATFORM=device")
    line = str(info.value)
    assert line == ("EGL platform device (EGL_PLATFORM=device) cannot be opened: this EGL has "
                    "no EGL_EXT_platform_device; unset EGL_PLATFORM to let pinfactory choose, "
                    "or ask for surfaceless (a machine with no EGL driver needs libegl1 "
                    "libgles2 libegl-mesa0 libgl1-mesa-dri (Debian/Raspberry Pi OS))")
    # Without a name, a missing platform is skipped for the next one.
    dpy, name, _ = open_display(EGL, ("device", "surfaceless"), client)
    assert name == "surfaceless"
    with pytest.raises(ValueError, match="platform = 'x11': must be one of auto, surfaceless"):
        platform_order("x11")


# --- the config key and `device run` -------------------------------------------------------
def test_renderer_key_defaults_to_auto_and_is_checked(tmp_path):
    assert EncoderSection().renderer == "auto"
    path = tmp_path / "d.toml"
    path.write_text('[encoder]\nrenderer = "gpu"\n')
    assert load_device_config(path).encoder.renderer == "gpu"
    path.write_text('[encoder]\nrenderer = "cpu"\n')
    with pytest.raises(ConfigError, match=r"\[encoder\] renderer = 'cpu': expected one of "
                                          r"'auto', 'gpu', 'any'"):
        load_device_config(path)


def test_device_run_refuses_llvmpipe_for_a_pi_bundle_in_one_line(tmp_path, bundles, capsys):
    bundles["pi-zero-2w"].write(tmp_path / "bundle")
    (tmp_path / "s.png").write_bytes(b"")  # never read: the encoder is refused first
    (tmp_path / "device.toml").write_text(f"""
[encoder]
bundle = "{tmp_path / 'bundle'}"
renderer = "gpu"
[capture]
type = "files"
paths = ["{tmp_path / 's.png'}"]
[actuator]
type = "log"
""")
    assert main(["device", "run", "--config", str(tmp_path / "device.toml")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "pi-zero-2w" in err[0] and "llvmpipe" in err[0], err
    assert 'renderer = "any"' in err[0]


# --- the GLES version the bundle needs -----------------------------------------------------
def test_a_gles3_bundle_on_a_gles2_context_is_refused_in_one_line(egl_context, bundles):
    with pytest.raises(GLVersionRefused) as info:
        GLExecutor(bundles["jetson-nano"], context=egl_context)
    line = str(info.value)
    assert "\n" not in line
    assert line == ("bundle profile = 'jetson-nano' (NVIDIA Jetson Nano, Maxwell GPU, GLES 3.2 "
                    "driver) needs a GLES 3 context, which this device's EGL does not give (the "
                    "context given is GLES 2); export the run with --profile pi-zero-2w, "
                    "llvmpipe")
    # the GLES 2 bundles run on the same context
    with GLExecutor(bundles["pi-zero-2w"], context=egl_context) as gl:
        assert gl.renderer_check == "any"


def _gles2_only_egl(monkeypatch):
    """EGL as a Pi's VC4 driver answers it: no GLES 3 context. eglCreateContext fails
    (EGL_BAD_MATCH), which `EGLContext` raises as EGLUnavailable; GLES 2 contexts are real."""
    from device.gl import executor as executor_mod

    def context(gles_major=2, **kwargs):
        if gles_major >= 3:
            raise EGLUnavailable("could not create a GLES 3 context (EGL error 0x3009)")
        return EGLContext(gles_major, **kwargs)

    monkeypatch.setattr(executor_mod, "EGLContext", context)


def test_device_run_refuses_a_gles3_bundle_where_egl_has_no_gles3(tmp_path, bundles, capsys,
                                                                  monkeypatch):
    _gles2_only_egl(monkeypatch)
    bundles["jetson-nano"].write(tmp_path / "bundle")
    (tmp_path / "s.png").write_bytes(b"")  # never read: the encoder is refused first
    (tmp_path / "device.toml").write_text(f"""
[encoder]
bundle = "{tmp_path / 'bundle'}"
[capture]
type = "files"
paths = ["{tmp_path / 's.png'}"]
[actuator]
type = "log"
""")
    assert main(["device", "run", "--config", str(tmp_path / "device.toml")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert "bundle profile = 'jetson-nano'" in err[0] and "needs a GLES 3 context" in err[0]
    assert "EGL error 0x3009" in err[0] and "--profile pi-zero-2w" in err[0]
