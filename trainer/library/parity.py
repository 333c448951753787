"""Parity between the torch encoder (training) and another executor (numpy reference, GL)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from trainer.library.miniconv import MiniConvEncoder


@dataclass(frozen=True)
class Parity:
    """Agreement of two uint8 feature maps over many elements."""

    elements: int
    exact_fraction: float
    max_difference: int

    def ok(self, min_exact: float = 0.999, max_diff: int = 1) -> bool:
        return self.exact_fraction >= min_exact and self.max_difference <= max_diff

    def line(self, label: str) -> str:
        return (f"{label}: {self.exact_fraction * 100:.3f}% of {self.elements} elements exact, "
                f"max difference {self.max_difference}")


def compare(a: np.ndarray, b: np.ndarray) -> Parity:
    if a.shape != b.shape:
        raise ValueError(f"feature maps differ in shape: {a.shape} vs {b.shape}")
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return Parity(int(d.size), float((d == 0).mean()), int(d.max(initial=0)))


def torch_encode(encoder: MiniConvEncoder, stacks: np.ndarray) -> np.ndarray:
    """(N, H, W, 3S) uint8 observations -> (N, K, H', W') uint8 through torch in eval mode."""
    # uint8 in: the encoder converts byte / 255 inside its first copy
    x = torch.from_numpy(np.ascontiguousarray(stacks)).permute(0, 3, 1, 2)
    encoder.eval()
    return encoder.encode_uint8(x).numpy()


def torch_vs_executor(encoder: MiniConvEncoder, executor, stacks: np.ndarray) -> Parity:
    """Compare torch eval output with `executor.encode_stack` on every observation."""
    ours = torch_encode(encoder, stacks)
    theirs = np.stack([executor.encode_stack(s) for s in stacks])
    return compare(ours, theirs)
