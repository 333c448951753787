"""Stable-Baselines3 features extractors: MiniConv (split into device and server parts) and the
NatureCNN baseline.

    PPO("CnnPolicy", env, policy_kwargs=dict(
        features_extractor_class=MiniConvExtractor,
        features_extractor_kwargs=dict(preset="miniconv-4", features_dim=256)))
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN

from shaders.spec import EncoderSpec, get_preset
from trainer.library.miniconv import MiniConvEncoder, MiniConvHead


def spec_for_observation(observation_space: gym.Space, preset: str | None = None,
                         spec: EncoderSpec | dict[str, Any] | None = None) -> EncoderSpec:
    """The encoder spec for a channel-first (3*S, H, W) uint8 image space.

    The preset's layers are kept; its input size and frame stack follow the observation.
    """
    if not isinstance(observation_space, gym.spaces.Box) or observation_space.dtype != np.uint8 \
            or len(observation_space.shape) != 3:
        raise ValueError(f"observation_space: expected a uint8 Box (channels, height, width), "
                         f"got {observation_space}")
    c, h, w = observation_space.shape
    if c % 3 != 0:
        raise ValueError(f"observation channels = {c}: must be 3 * frame_stack (RGB frames, "
                         "channel-first)")
    if spec is None:
        base = get_preset(preset or "miniconv-4")
    elif isinstance(spec, dict):
        base = EncoderSpec.from_dict(spec)
    else:
        base = spec
    resolved = EncoderSpec(base.name, h, w, c // 3, base.layers)
    resolved.validate()
    return resolved


class MiniConvExtractor(BaseFeaturesExtractor):
    """MiniConv encoder (device part) followed by its head (server part).

    The split point is explicit: `encoder` is what the device runs in GLSL, `head` is what the
    policy server runs on the uint8 map the device sends. Requires SB3's default image
    normalisation (inputs are byte / 255).
    """

    def __init__(self, observation_space: gym.spaces.Box, preset: str = "miniconv-4",
                 spec: EncoderSpec | dict[str, Any] | None = None,
                 features_dim: int = 256, first_conv: str = "auto") -> None:
        resolved = spec_for_observation(observation_space, preset, spec)
        super().__init__(observation_space, features_dim)
        self.spec = resolved
        self.encoder = MiniConvEncoder(resolved, first_conv)
        self.head = MiniConvHead(resolved.output_shape, features_dim)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(observations))


ENCODERS = ("miniconv-4", "miniconv-16", "nature-cnn")


def policy_kwargs_for(encoder: str, features_dim: int = 256,
                      first_conv: str = "auto") -> dict[str, Any]:
    """SB3 `policy_kwargs` selecting one of `ENCODERS` (MiniConv's `first_conv` form recorded
    only where forced: "auto" is each machine's own measurement)."""
    if encoder == "nature-cnn":
        return dict(features_extractor_class=NatureCNN,
                    features_extractor_kwargs=dict(features_dim=features_dim))
    get_preset(encoder)
    kwargs: dict[str, Any] = dict(preset=encoder, features_dim=features_dim)
    if first_conv != "auto":
        kwargs["first_conv"] = first_conv
    return dict(features_extractor_class=MiniConvExtractor, features_extractor_kwargs=kwargs)


def nature_cnn_macs(observation_shape: tuple[int, int, int]) -> int:
    """Multiply-adds per frame of SB3's NatureCNN convolutional stack (the baseline)."""
    c, h, w = observation_shape
    total = 0
    for out_c, k, s in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):
        h, w = (h - k) // s + 1, (w - k) // s + 1
        total += out_c * h * w * c * k * k
        c = out_c
    return total
