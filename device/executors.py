"""Choosing an encoder executor: the GL executor, or the numpy reference when asked for."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shaders.bundle import Bundle
from shaders.preprocess import Preprocess, bundle_preprocess
from shaders.reference import NumpyExecutor
from shaders.spec import EncoderSpec
from shaders.tensorfile import load_tensors

EXECUTORS = ("gl", "numpy")


def open_executor(kind: str, spec: EncoderSpec, weights: dict[str, np.ndarray],
                  profile: str = "llvmpipe", preprocess: Preprocess | None = None):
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


def open_bundle_executor(bundle: Bundle | str | Path, kind: str = "gl", renderer: str = "any"):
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
        import tempfile

        spec = EncoderSpec.from_dict(bundle.manifest["encoder"])
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "weights.safetensors"
            path.write_bytes(bundle.files[bundle.manifest["weights"]])
            return NumpyExecutor(spec, load_tensors(path), bundle_preprocess(bundle.manifest)[0])
    raise ValueError(f"executor = {kind!r}: must be one of {', '.join(EXECUTORS)}")
