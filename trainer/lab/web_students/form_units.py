"""The form environment's policy units: pixel actor-critics with per-unit action sets, and
their warm start by imitation of the DOM teacher.

The router has one output per unit of :data:`trainer.hosts.webhost.form.UNITS` (typing, clicking,
scrolling); unit ``i``'s network covers the whole action space but masks every action outside
``FormEnv.unit_actions(UNITS[i])`` (log-probability -1e9, probability exactly 0), so a hard
call of the typing unit can only type or wait, and a soft mixture's weight on a unit is the
mass of that unit's kind of action. :func:`form_nets` is a ``NetFactory`` for
:class:`trainer.library.routing.hard.HardRouting` and
:class:`trainer.library.routing.soft.SoftRouting`.

Imitation (:func:`imitate`): the router learns which unit the teacher's next action belongs to;
each unit learns the teacher's action where it is of the unit's kind and ``wait`` elsewhere (so
a unit still committed after its action has been taken waits rather than acting twice); value
heads optionally learn the teacher's return to go.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from trainer.hosts.webhost.form import KIND_UNIT, UNITS, WAIT, FormEnv
from trainer.library.routing.nets import NetFactory

MASKED = -1e9


def pixel_tensor(obs: np.ndarray) -> torch.Tensor:
    """uint8 (..., H, W, 3) frames as a float batch of ink, 1 - x / 255 (the white page is 0,
    so what the network sees is the text, borders and focus rings on it)."""
    x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
    if x.ndim == 3:
        x = x.unsqueeze(0)
    return 1.0 - x / 255.0


class PixelActorCritic(nn.Module):
    """conv(16, 5, /2) -> conv(32, 3, /2) -> conv(32, 3, /2) -> linear(hidden), policy and
    value heads; actions outside ``allowed`` (None: all) get probability 0."""

    def __init__(self, n_out: int, obs_shape: tuple[int, int], allowed: Sequence[int] | None
                 = None, hidden: int = 128) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(3, 16, 5, stride=2), nn.ReLU(),
                                  nn.Conv2d(16, 32, 3, stride=2), nn.ReLU(),
                                  nn.Conv2d(32, 32, 3, stride=2), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 3, *obs_shape)).shape[1]
        self.body = nn.Sequential(nn.Linear(flat, hidden), nn.Tanh())
        self.pi = nn.Linear(hidden, n_out)
        self.v = nn.Linear(hidden, 1)
        mask = torch.zeros(n_out, dtype=torch.bool)
        mask[list(allowed) if allowed is not None else slice(None)] = True
        self.register_buffer("allowed", mask)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(self.conv(x.permute(0, 3, 1, 2)))
        logits = self.pi(h).masked_fill(~self.allowed, MASKED)
        return torch.log_softmax(logits, dim=-1), self.v(h).squeeze(-1)


def form_nets(env: FormEnv) -> NetFactory:
    """A factory of the router and the typing, clicking and scrolling units for ``env``."""
    shape = tuple(env.observation_space.shape[:2])
    unit_actions = [env.unit_actions(u) for u in UNITS]

    def make(k: int, n_actions: int) -> tuple[nn.Module, list[nn.Module]]:
        if k != len(UNITS):
            raise ValueError(f"k = {k}: the form graph has {len(UNITS)} units ({', '.join(UNITS)})")
        return (PixelActorCritic(k, shape),
                [PixelActorCritic(n_actions, shape, allowed) for allowed in unit_actions])
    return make


def unit_labels(env: FormEnv, actions: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Imitation targets: the router's unit per step (N,) and each unit's action (K, N)."""
    unit = np.array([UNITS.index(KIND_UNIT[env.kind(a)]) for a in actions])
    per_unit = np.array([[a if unit[t] == i else WAIT for t, a in enumerate(actions)]
                         for i in range(len(UNITS))])
    return unit, per_unit


def fit_form_net(net: nn.Module, obs: torch.Tensor, labels: np.ndarray, updates: int, seed: int,
                 values: np.ndarray | None = None, lr: float = 1e-3, batch: int = 64) -> float:
    """``updates`` Adam steps of cross-entropy on ``net``'s log-probabilities over random
    minibatches (plus half the squared error of its value against ``values`` if given); the
    final training accuracy."""
    gen = torch.Generator().manual_seed(seed)
    y = torch.as_tensor(labels, dtype=torch.long)
    v = None if values is None else torch.as_tensor(values, dtype=torch.float32)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    n = len(y)
    for _ in range(updates):
        idx = torch.randint(n, (min(batch, n),), generator=gen)
        log_probs, value = net(obs[idx])
        loss = nn.functional.nll_loss(log_probs, y[idx])
        if v is not None:
            loss = loss + 0.5 * ((value - v[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return float((net(obs)[0].argmax(-1) == y).float().mean())


def imitate(router: nn.Module, units: Sequence[nn.Module], env: FormEnv,
            observations: Sequence[np.ndarray], actions: Sequence[int], *, updates: int = 250,
            values: Sequence[float] | None = None, seed: int = 0) -> dict[str, float]:
    """Warm-start the router and the units on teacher steps (and their value heads on
    ``values``, e.g. the teacher's discounted return to go, so that the first PPO updates do
    not start from a random critic); training accuracy of each."""
    if not observations or len(observations) != len(actions):
        raise ValueError(f"imitation needs as many observations ({len(observations)}) as "
                         f"actions ({len(actions)}), at least one")
    obs = pixel_tensor(np.stack(observations))
    unit, per_unit = unit_labels(env, actions)
    v = None if values is None else np.asarray(values, dtype=np.float64)
    out = {"router": fit_form_net(router, obs, unit, updates, seed, v)}
    for i, (name, net) in enumerate(zip(UNITS, units, strict=True)):
        out[name] = fit_form_net(net, obs, per_unit[i], updates, seed + 1 + i, v)
    return out


__all__ = ["PixelActorCritic", "fit_form_net", "form_nets", "imitate", "pixel_tensor",
           "unit_labels"]
