"""GL objects counted by asking the driver (device.gl.objects): an executor's count is what it
made, stays flat while it encodes, and a leaked texture or buffer shows; the live metrics carry
the count."""

from __future__ import annotations

import types

import numpy as np
import pytest

from device.capture.colour import TC358743_UYVY
from device.gl.executor import GLExecutor
from device.gl.objects import count_gl_objects
from device.metrics import LiveMetrics
from device.runtime import RunStats
from shaders.compiler import compile_encoder
from shaders.spec import PRESETS
from shaders.weights import random_weights

SPEC = PRESETS["miniconv-4"]


@pytest.fixture(scope="module")
def bundle():
    return compile_encoder(SPEC, random_weights(SPEC, np.random.default_rng(0)), "llvmpipe")


def test_an_executor_counts_what_it_made_and_stays_flat(bundle):
    with GLExecutor(bundle) as ex:
        made = ex.gl_objects()
        assert made["textures"] == len(ex.textures)
        assert made["framebuffers"] == len(ex.fbos)
        assert made["buffers"] == 1  # the quad
        assert made["programs"] == len(ex.passes)
        rng = np.random.default_rng(1)
        for _ in range(30):
            ex.push_frame(rng.integers(0, 256, (96, 128, 3), np.uint8))
        ex.push_frame(rng.integers(0, 256, (72, 160, 4), np.uint8))  # another capture size
        assert ex.gl_objects() == made
        uyvy = rng.integers(0, 256, (48, 128), np.uint8)
        ex.push_uyvy(uyvy, TC358743_UYVY)  # its conversion pass: made once, then reused
        with_uyvy = ex.gl_objects()
        assert with_uyvy["programs"] == made["programs"] + 1
        for _ in range(10):
            ex.push_uyvy(uyvy, TC358743_UYVY)
        assert ex.gl_objects() == with_uyvy


def test_a_leaked_texture_or_buffer_is_counted(bundle):
    with GLExecutor(bundle) as ex:
        gl = ex.gl
        before = ex.gl_objects()
        tex = gl.glGenTextures(1)
        gl.glBindTexture(gl.GL_TEXTURE_2D, tex)  # a texture exists once bound
        buf = gl.glGenBuffers(1)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, buf)
        after = ex.gl_objects()
        assert after["textures"] == before["textures"] + 1
        assert after["buffers"] == before["buffers"] + 1
        gl.glDeleteTextures(1, [tex])
        gl.glDeleteBuffers(1, [buf])
        ex.bind_quad()
        assert ex.gl_objects() == before
        # names above the highest one asked about are outside the count
        assert count_gl_objects(gl, 0, margin=0) == dict.fromkeys(before, 0)


def test_live_metrics_carry_a_gl_encoders_objects(bundle):
    sink = types.SimpleNamespace(name="log", counters=lambda: {"sent": 0})
    records: list[dict] = []
    with GLExecutor(bundle) as ex:
        runtime = types.SimpleNamespace(stats=RunStats(), connected=True, sink=sink,
                                        encoder=ex)
        LiveMetrics(runtime, "pi", records.append).close()
        assert records[-1]["gl_objects"] == ex.gl_objects()
    runtime.encoder = None  # server-only: no GL
    LiveMetrics(runtime, "pi", records.append).close()
    assert "gl_objects" not in records[-1]
