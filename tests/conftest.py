"""Shared fixtures: one headless EGL context for every GL test in the session."""

from __future__ import annotations

import os
import tempfile

import pytest

os.environ.setdefault("EGL_PLATFORM", "surfaceless")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# Per-machine caches (the measured encoder choice, trainer.library.encoder_tuning) go to a directory
# of the session's own, never the user's ~/.cache; subprocesses inherit it.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="pinfactory-test-cache-")


@pytest.fixture(scope="session")
def egl_context():
    """A GLES 2.0 context on the machine's EGL driver (Mesa llvmpipe in CI)."""
    from device.gl.egl import EGLContext

    ctx = EGLContext(gles_major=2)
    yield ctx
    ctx.close()


@pytest.fixture(scope="session")
def egl_context_es3():
    """A GLES 3 context."""
    from device.gl.egl import EGLContext

    ctx = EGLContext(gles_major=3)
    yield ctx
    ctx.close()


@pytest.fixture(autouse=True)
def _shared_gl_context_current(request):
    """The test's shared context, current again: an executor that closed its own context in
    an earlier test leaves none current."""
    for name in ("egl_context", "egl_context_es3"):
        if name in request.fixturenames:
            request.getfixturevalue(name).make_current()
