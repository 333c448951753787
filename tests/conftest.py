"""Shared fixtures: one headless EGL context for every GL test in the session."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("EGL_PLATFORM", "surfaceless")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.fixture(scope="session")
def egl_context():
    """A GLES 2.0 context on the machine's EGL driver (Mesa llvmpipe in CI)."""
    from device.gl.egl import EGLContext

    ctx = EGLContext(gles_major=2)
    yield ctx
    ctx.close()


@pytest.fixture(scope="session")
def egl_context_es3():
    from device.gl.egl import EGLContext

    ctx = EGLContext(gles_major=3)
    yield ctx
    ctx.close()
