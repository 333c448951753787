"""Action-conditioned gradient saliency (thesis eq. in section 5.6.1).

    S_t = Norm(|d log pi_T(a_t | o_t) / d o_t|)

taken with respect to the teacher's normalised input (codes divided by their ranges), the same
(7, 7, 3) shape as the observation; Norm divides each frame by its maximum (all-zero frames
stay zero). Computed with captum's ``Saliency``.
"""

from __future__ import annotations

import numpy as np
import torch

from trainer.lab.synthesis.teacher import Teacher
from trainer.library.routing.nets import _SCALE


def saliency(teacher: Teacher, obs: np.ndarray, actions: np.ndarray,
             size: int = 2048) -> np.ndarray:
    """Per-frame-normalised |gradient| maps, float32 (N, 7, 7, 3)."""
    from captum.attr import Saliency

    attr = Saliency(teacher.log_probs)
    out = []
    for i in range(0, len(obs), size):
        x = torch.as_tensor(obs[i:i + size], dtype=torch.float32).requires_grad_(True)
        target = torch.as_tensor(actions[i:i + size], dtype=torch.int64)
        g = attr.attribute(x, target=target, abs=True).detach() * _SCALE  # d/d(x / scale)
        out.append(g.numpy())
    maps = np.concatenate(out).astype(np.float32) if out else np.zeros((0, 7, 7, 3), np.float32)
    peak = maps.reshape(len(maps), -1).max(axis=1)
    return maps / np.where(peak > 0, peak, 1.0)[:, None, None, None]
