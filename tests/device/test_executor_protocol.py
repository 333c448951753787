"""Both executors are one `Executor` (issue 28): the same methods, one observation check, and
only the GL executor converts UYVY on the GPU."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from device.executors import Executor, UYVYExecutor, open_bundle_executor
from shaders.compiler import compile_encoder
from shaders.executor import Executor as ShadersExecutor
from shaders.reference import NumpyExecutor
from shaders.spec import PRESETS
from shaders.weights import random_weights

SPEC = PRESETS["miniconv-4"]
MEMBERS = ("name", "spec", "output_shape", "check_stack", "encode_stack", "push_frame", "reset",
           "close")


@pytest.fixture(scope="module")
def bundle():
    return compile_encoder(SPEC, random_weights(SPEC, np.random.default_rng(0)), "llvmpipe")


def test_the_protocol_is_the_members_every_executor_has():
    assert Executor is ShadersExecutor
    assert set(MEMBERS) <= set(dir(Executor)) | set(Executor.__annotations__)
    assert not hasattr(Executor, "push_uyvy") and hasattr(UYVYExecutor, "push_uyvy")


def _signatures_match(cls: type) -> None:
    for name in ("check_stack", "encode_stack", "push_frame", "reset", "close"):
        want = list(inspect.signature(getattr(Executor, name)).parameters)
        assert list(inspect.signature(getattr(cls, name)).parameters) == want, (cls, name)


def test_the_numpy_executor_is_an_executor(bundle):
    ex = open_bundle_executor(bundle, "numpy")
    assert isinstance(ex, NumpyExecutor) and isinstance(ex, Executor)
    assert not isinstance(ex, UYVYExecutor)
    _signatures_match(NumpyExecutor)


def test_the_gl_executor_is_an_executor_that_takes_uyvy(egl_context, bundle):
    from device.gl.executor import GLExecutor

    _signatures_match(GLExecutor)
    with GLExecutor(bundle, context=egl_context) as gl:
        assert isinstance(gl, Executor) and isinstance(gl, UYVYExecutor)


def test_both_refuse_a_bad_observation_with_the_same_line(egl_context, bundle):
    from device.gl.executor import GLExecutor

    bad = np.zeros((84, 84, 9), np.float32)
    messages = []
    with GLExecutor(bundle, context=egl_context) as gl:
        for ex in (gl, NumpyExecutor.from_bundle(bundle)):
            with pytest.raises(ValueError) as err:
                ex.check_stack(bad)
            messages.append(str(err.value))
    assert messages[0] == messages[1] == (
        "observation: expected uint8 (84, 84, 9) (height, width, 3*frame_stack), got float32 "
        "(84, 84, 9)")
