"""Masking validation: does saliency point at decision-relevant input?

On held-out episodes (seeds not used by the rollouts) the teacher acts on observations whose
top ``fraction`` most salient components (its own saliency at that step, for the action it
would take unmasked) are set to 0 (MiniGrid's "unseen" code), and, as the control, on the same
number of components chosen at random. Success rates of unmasked, top-masked and
random-masked teachers are compared.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from trainer.lab.synthesis.rollouts import collect
from trainer.lab.synthesis.saliency import saliency
from trainer.lab.synthesis.teacher import Teacher

FRACTION = 0.20


def masked_actor(teacher: Teacher, mode: str, fraction: float, rng: np.random.Generator):
    """act(obs) of a teacher that sees ``obs`` with ``fraction`` of its components masked."""
    def act(obs: np.ndarray) -> int:
        x = np.array(obs, copy=True)
        n = int(round(fraction * x.size))
        if mode == "top":
            with torch.no_grad():
                logp = teacher.log_probs(torch.as_tensor(x[None], dtype=torch.float32))[0]
            greedy = int(torch.argmax(logp))
            s = saliency(teacher, x[None], np.array([greedy]))[0]
            idx = np.argsort(-s.reshape(-1), kind="stable")[:n]
        elif mode == "random":
            idx = rng.choice(x.size, n, replace=False)
        else:
            idx = np.zeros(0, np.int64)
        x.reshape(-1)[idx] = 0
        return teacher.act(x, rng)
    return act


def validate(teacher: Teacher, env_id: str, episodes: int, seed: int,
             fraction: float = FRACTION) -> dict[str, Any]:
    """Success and return over ``episodes`` episodes per mode: none, top, random."""
    out: dict[str, Any] = {"fraction": fraction, "episodes": episodes, "seed": seed}
    for mode in ("none", "top", "random"):
        rng = np.random.default_rng(seed)
        ok, ret = [], []
        for ep in range(episodes):
            data = collect(teacher, env_id, 1, seed + ep, masked_actor(teacher, mode, fraction,
                                                                        rng))
            ok.append(bool(data["ep_success"][0]))
            ret.append(float(data["ep_return"][0]))
        out[mode] = {"success_pct": 100.0 * float(np.mean(ok)), "return": float(np.mean(ret))}
    return out
