"""Choosing an encoder executor: the GL executor, or the numpy reference when asked for.

Every executor is a `shaders.executor.Executor` (re-exported here); the GL executor is also a
`UYVYExecutor`, converting a captured UYVY buffer on the GPU.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from shaders.bundle import Bundle
from shaders.executor import Executor
from shaders.preprocess import CropWindow, Preprocess
from shaders.reference import NumpyExecutor
from shaders.spec import EncoderSpec

if TYPE_CHECKING:
    from device.capture.colour import Encoding

EXECUTORS = ("gl", "numpy")
__all__ = ["EXECUTORS", "Executor", "UYVYExecutor", "open_bundle_executor", "open_executor"]


@runtime_checkable
class UYVYExecutor(Executor, Protocol):
    """An executor that also takes a captured UYVY buffer (H, W*2) and converts it on the GPU:
    `push_frame` of the frame `decode_uyvy(buf, encoding)` gives, byte for byte."""

    def push_uyvy(self, buf: np.ndarray, encoding: Encoding = ...,
                  crop: CropWindow | None = None) -> np.ndarray: ...


def open_executor(kind: str, spec: EncoderSpec, weights: dict[str, np.ndarray],
                  profile: str = "llvmpipe", preprocess: Preprocess | None = None) -> Executor:
    """An executor for a spec and weights; "gl" compiles a bundle for `profile` in memory.

    `preprocess` is the training run's filter and crop (nearest, whole frame by default).
    """
    if kind == "numpy":
        return NumpyExecutor(spec, weights, preprocess)
    if kind == "gl":
        from shaders.compiler import compile_encoder

        return open_bundle_executor(compile_encoder(spec, weights, profile,
                                                    preprocess=preprocess), "gl")
    raise ValueError(f"executor = {kind!r}: must be one of {', '.join(EXECUTORS)}")


def open_bundle_executor(bundle: Bundle | str | Path, kind: str = "gl",
                         renderer: str = "any") -> Executor:
    """An executor for a compiled bundle (a verified directory or an in-memory bundle).

    The numpy executor is used only when `kind` asks for it; a machine without EGL raises
    `device.gl.egl.EGLUnavailable` (a RuntimeError) naming the packages that provide it.
    `renderer` is the GL renderer check (`device.gl.renderer`; `[encoder] renderer`): a
    refused renderer raises `device.gl.renderer.RendererRefused` (a RuntimeError).
    """
    if not isinstance(bundle, Bundle):
        bundle = Bundle.load(bundle)
    if kind == "gl":
        from device.gl.executor import GLExecutor

        return GLExecutor(bundle, renderer=renderer)
    if kind == "numpy":
        return NumpyExecutor.from_bundle(bundle)
    raise ValueError(f"executor = {kind!r}: must be one of {', '.join(EXECUTORS)}")
