"""A pointing student as a training run that `pinfactory export` and `pinfactory serve` take.

The student is a MiniConv encoder (the device part) and a spatial-softmax head (the server
part: a 1x1 projection of the K x H' x W' map to one logit per cell, a softmax over the cells,
and the expected cell position, x and y in -1..1 over the task area; or several such points
weighed by a gate over the whole map). Saved as an SB3 PPO
model whose features extractor is :class:`PointerExtractor` (a :class:`MiniConvExtractor`
with this head) and whose action layer is the affine map from task-area coordinates to the
whole screen's, with the click value fixed at 1: the server's deterministic action is then
the (3,) action of ``[actuator] mapping = "absolute"``, ``button = "click"``, as is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from shaders.preprocess import Preprocess
from trainer.library.extractor import MiniConvExtractor
from trainer.library.miniconv import MiniConvEncoder


class SpatialSoftmaxHead(nn.Module):
    """(B, K, H', W') stored values (float in [0, 1], or the uint8 map) -> (B, 2) x, y.

    A 1x1 projection to one logit per cell, a softmax over the cells, the expected cell
    position. With ``modes`` M > 1 there are M such logit maps, each giving a point, and a
    gate (a linear layer over the whole map, softmax over the M) that weighs them: the cells'
    logits see only their receptive field, the gate the whole page, so a page whose state
    decides what to click (expanded or not) can point at one of several visible things."""

    def __init__(self, feature_shape: tuple[int, int, int], sharpness: float = 10.0,
                 modes: int = 1) -> None:
        super().__init__()
        if not 1 <= modes <= 8:
            raise ValueError(f"modes = {modes}: out of range 1..8")
        k, h, w = feature_shape
        self.feature_shape = tuple(feature_shape)
        self.modes = modes
        self.logit = nn.Conv2d(k, modes, 1)
        self.gate = nn.Linear(k * h * w, modes) if modes > 1 else None
        self.sharpness = sharpness
        gy, gx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w),
                                indexing="ij")
        self.register_buffer("gx", gx.flatten())
        self.register_buffer("gy", gy.flatten())

    def parts(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The modes' points (B, M, 2) and the gate's weights (B, M)."""
        if features.dtype == torch.uint8:
            features = features.float() / 255.0
        p = torch.softmax(self.logit(features).flatten(2) * self.sharpness, dim=2)
        points = torch.stack([(p * self.gx).sum(2), (p * self.gy).sum(2)], 2)
        if self.gate is None:
            return points, torch.ones(points.shape[:2], dtype=points.dtype)
        return points, torch.softmax(self.gate(features.flatten(1)), dim=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        points, gate = self.parts(features)
        return (gate.unsqueeze(2) * points).sum(1)


class PointerExtractor(MiniConvExtractor):
    """MiniConv encoder + :class:`SpatialSoftmaxHead` (``features_dim`` is 2: x, y)."""

    def __init__(self, observation_space: gym.spaces.Box, preset: str = "miniconv-4",
                 spec: Any = None, features_dim: int = 2, sharpness: float = 10.0,
                 modes: int = 1) -> None:
        super().__init__(observation_space, preset, spec, features_dim=2)
        self.head = SpatialSoftmaxHead(self.spec.output_shape, sharpness, modes)


def folded(weight: torch.Tensor, bias: torch.Tensor, rgb: torch.Tensor | None
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """The first conv's (weight, bias) on the raw frame ``x`` that equal ``(weight, bias)`` on
    the inverted frame ``1 - x``: w' = -w, b' = b + the sum of w over the RGB channels ``rgb``
    (all of them if None). Differentiable (a student may train through it).

    Exact everywhere, padding included, when the inverted frame is taken to be padded with
    ones: the device pads the raw frame with zeros, and 1 - 0 = 1. A layer trained on
    ``1 - x`` padded with zeros instead (torch's own padding) differs from its fold on the
    map's padded rows and columns."""
    w = weight if rgb is None else weight.index_select(1, rgb)
    return -weight, bias + w.sum(dim=(1, 2, 3))


def fold_inversion(encoder: MiniConvEncoder) -> None:
    """Make ``encoder``'s first conv read the raw frame ``x`` as it read ``1 - x`` (padded with
    ones, see :func:`folded`), in place: on mostly white pages a fresh layer then starts inside
    its [0, 1] store range."""
    conv = encoder.layers[0].conv
    with torch.no_grad():
        w, b = folded(conv.weight, conv.bias, encoder.layers[0].input_channels)
        conv.weight.copy_(w)
        conv.bias.copy_(b)


def task_to_screen(origin: tuple[int, int], screen: tuple[int, int],
                   task_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Scale and offset (per axis, x then y) taking task-area -1..1 to whole-screen -1..1, as
    BrowserEnv's absolute action does: pixel = origin + (v + 1) / 2 * (size - 1).
    ``screen`` and ``task_size`` are (width, height)."""
    o, s, t = (np.asarray(v, np.float64) for v in (origin, screen, task_size))
    scale = (t - 1) / (s - 1)
    offset = (2 * o + t - 1) / (s - 1) - 1
    return scale, offset


class _Spaces(gym.Env):
    """An environment that only carries the spaces a model is built with."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any):
        return self.observation_space.sample(), 0.0, True, False, {}


def save_student_run(encoder: MiniConvEncoder, head: SpatialSoftmaxHead, out: str | Path, *,
                     preprocess: Preprocess, origin: tuple[int, int],
                     screen: tuple[int, int], task_size: tuple[int, int], task: str,
                     extra: dict[str, Any] | None = None) -> Path:
    """Write the student as `pinfactory train` writes a run (model.zip, train.json,
    encoder.json with the encoder's weights and ``preprocess``), for a host whose task area
    starts at screen pixel ``origin`` on a ``screen`` (width, height) display."""
    from stable_baselines3 import PPO

    from trainer.library.training import TrainConfig, save_run

    spec = encoder.spec
    obs_space = gym.spaces.Box(0, 255, (spec.observation_channels, spec.height, spec.width),
                               np.uint8)
    act_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    model = PPO("CnnPolicy", _Spaces(obs_space, act_space), n_steps=8, batch_size=8,
                device="cpu", policy_kwargs=dict(
                    features_extractor_class=PointerExtractor,
                    features_extractor_kwargs=dict(spec=spec.to_dict(),
                                                   sharpness=head.sharpness,
                                                   modes=head.modes),
                    net_arch=dict(pi=[], vf=[])))
    extractor = model.policy.features_extractor
    extractor.encoder.load_state_dict(encoder.state_dict())
    extractor.head.load_state_dict(head.state_dict())
    scale, offset = task_to_screen(origin, screen, task_size)
    with torch.no_grad():
        action_net = model.policy.action_net
        action_net.weight.zero_()
        action_net.weight[0, 0], action_net.weight[1, 1] = float(scale[0]), float(scale[1])
        action_net.bias.copy_(torch.tensor([offset[0], offset[1], 1.0]))
    cfg = TrainConfig(algo="ppo", task=task, encoder=spec.name, steps=0, out=str(out),
                      features_dim=2, n_envs=1, filter=preprocess.filter, crop=True,
                      progress=False, tensorboard=False)
    return save_run(model, cfg, extra={"student": "spatial-softmax", "origin": list(origin),
                                       "screen": list(screen), **(extra or {})},
                    preprocess=preprocess)
