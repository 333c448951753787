"""Policy heads loaded from a training run: uint8 feature maps (split mode) or raw observations
(server-only mode) -> deterministic actions, in batches.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.extractor import MiniConvExtractor
from trainer.training import algo_class, find_extractor


class PolicyHead:
    """The server part of a trained split policy (and, for the baseline, the whole network)."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.policy = model.policy
        self.policy.set_training_mode(False)
        self.extractor = find_extractor(model)
        if not isinstance(self.extractor, MiniConvExtractor):
            raise ValueError(f"{type(self.extractor).__name__}: only MiniConv policies split "
                             "into a device encoder and a server head")
        self.spec = self.extractor.spec
        self.feature_shape = tuple(self.spec.output_shape)
        self.action_space = model.action_space

    @classmethod
    def load(cls, run_dir: str | Path) -> PolicyHead:
        """Load `pinfactory train`'s output directory (model.zip and train.json)."""
        d = Path(run_dir)
        if not (d / "train.json").exists() or not (d / "model.zip").exists():
            raise FileNotFoundError(f"{d}: not a training run (needs train.json and model.zip)")
        algo = json.loads((d / "train.json").read_text())["algo"]
        return cls(algo_class(algo).load(d / "model.zip", device="cpu"))

    @torch.no_grad()
    def act_features(self, features: np.ndarray) -> np.ndarray:
        """(B, K, H', W') uint8 -> (B, ...) actions."""
        x = torch.from_numpy(np.ascontiguousarray(features))
        return self._act(self.extractor.head(x))

    @torch.no_grad()
    def act_observations(self, stacks: np.ndarray) -> np.ndarray:
        """(B, H, W, 3S) uint8 preprocessed observations -> actions, the whole network here."""
        x = torch.from_numpy(np.ascontiguousarray(stacks)).permute(0, 3, 1, 2).float() / 255.0
        return self._act(self.extractor(x))

    def _act(self, features: torch.Tensor) -> np.ndarray:
        p = self.policy
        if hasattr(p, "mlp_extractor"):  # PPO / A2C
            latent = p.mlp_extractor.forward_actor(features)
            return p._get_action_dist_from_latent(latent).get_actions(deterministic=True).numpy()
        if hasattr(p, "q_net"):  # DQN
            return p.q_net.q_net(features).argmax(dim=1).numpy()
        actor = p.actor  # SAC / TD3 / DDPG: squashed actions in [-1, 1]
        if hasattr(actor, "latent_pi"):
            scaled = torch.tanh(actor.mu(actor.latent_pi(features)))
        else:
            scaled = actor.mu(features)
        return p.unscale_action(scaled.numpy())
