"""What every encoder executor is: the interface the GL executor (`device.gl.executor`) and the
numpy reference (`shaders.reference`) share, and the observation check they both apply.

It lives in `shaders` because the numpy executor does: the lowest part both executors import.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from shaders.preprocess import CropWindow
    from shaders.spec import EncoderSpec


@runtime_checkable
class Executor(Protocol):
    """An encoder executor: observations or captured frames in, (K, H', W') uint8 features out.

    `encode_stack` takes a preprocessed (H, W, 3*S) uint8 observation, as training sees it, and
    replaces the frame stack; `push_frame` preprocesses one captured frame into the stack (the
    first frame after `reset` fills it) and encodes the stack; `close` releases what the
    executor holds.
    """

    name: str  # "gl", "numpy", ...
    spec: EncoderSpec

    @property
    def output_shape(self) -> tuple[int, int, int]: ...

    def check_stack(self, stack: np.ndarray) -> None: ...

    def encode_stack(self, stack: np.ndarray) -> np.ndarray: ...

    def push_frame(self, frame: np.ndarray, crop: CropWindow | None = None) -> np.ndarray: ...

    def reset(self) -> None: ...

    def close(self) -> None: ...


def check_observation(spec: EncoderSpec, stack: np.ndarray) -> None:
    """Refuse anything but the (height, width, 3*frame_stack) uint8 observation `spec` reads."""
    want = (spec.height, spec.width, spec.observation_channels)
    if not isinstance(stack, np.ndarray) or stack.dtype != np.uint8 or stack.shape != want:
        got = f"{stack.dtype} {stack.shape}" if isinstance(stack, np.ndarray) else type(stack)
        raise ValueError(f"observation: expected uint8 {want} (height, width, 3*frame_stack), "
                         f"got {got}")
