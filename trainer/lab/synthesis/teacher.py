"""The teacher: a Stable-Baselines3 PPO policy on the 7x7x3 view, trained here or loaded.

Its network is the thesis's compact convolutional policy (section 5.6.2): conv(16, 2x2) ->
conv(32, 2x2) -> linear(64), with linear policy and value heads. ``Teacher`` exposes what the
later stages need as differentiable torch functions of a raw observation batch: the action
log-probabilities (for saliency and distillation) and the 64-unit hidden state (a baseline's
clustering feature).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from trainer.lab.synthesis.grid_envs import make_env
from trainer.library.routing.nets import _SCALE
from trainer.library.sb3_logs import without_stray_logs

# SB3 PPO settings of the teacher (also the "teacher hyperparameters" of a baseline)
TEACHER_PPO: dict[str, Any] = {"n_steps": 128, "batch_size": 256, "n_epochs": 4,
                               "learning_rate": 2.5e-4, "ent_coef": 0.01, "gamma": 0.99,
                               "gae_lambda": 0.95, "clip_range": 0.2}
N_ENVS = 8


class GridExtractor(BaseFeaturesExtractor):
    """conv(16, 2x2) -> conv(32, 2x2) -> linear(features_dim), on raw MiniGrid codes."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 64) -> None:
        super().__init__(observation_space, features_dim)
        side = observation_space.shape[0] - 2
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 2), nn.ReLU(), nn.Conv2d(16, 32, 2), nn.ReLU(), nn.Flatten(),
            nn.Linear(32 * side * side, features_dim), nn.ReLU(),
        )

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net((observations / _SCALE).permute(0, 3, 1, 2))


def new_model(vec: Any, seed: int) -> Any:
    """An untrained teacher: SB3 PPO with ``GridExtractor`` and linear heads on ``vec``."""
    from stable_baselines3 import PPO

    return without_stray_logs(PPO("MlpPolicy", vec, seed=seed, device="cpu", verbose=0,
                                  policy_kwargs={"features_extractor_class": GridExtractor,
                                                 "net_arch": {"pi": [], "vf": []}},
                                  **TEACHER_PPO))


def train_teacher(env_id: str, steps: int, seed: int, path: Path, progress: Any = None,
                  curriculum: tuple[str, ...] = ()) -> Any:
    """Train the teacher with PPO for ``steps`` environment steps and save it to ``path``.

    ``curriculum``: easier MiniGrid ids (same view and actions) trained on first; the budget
    is split equally between them and ``env_id``, which comes last.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    envs = (*curriculum, env_id)
    model = None
    for i, name in enumerate(envs):
        vec = VecMonitor(DummyVecEnv([lambda name=name: make_env(name)] * N_ENVS))
        vec.seed(seed + i)
        if model is None:
            model = new_model(vec, seed)
        else:
            model.set_env(vec)
        share = steps // len(envs) if i < len(envs) - 1 else steps - (steps // len(envs)) * i
        model.learn(total_timesteps=share, callback=progress, reset_num_timesteps=False)
        vec.close()
    save_teacher(model, path)
    return model


def save_teacher(model: Any, path: str | Path) -> None:
    """Save a trained teacher at ``path`` (``P.zip``): ``P.json`` + ``P.safetensors``, which
    `load_teacher` reads, and SB3's ``P.zip`` for SB3's own tools."""
    from trainer.library.run_files import save_policy

    model.save(str(path))
    save_policy(model, path)


def load_teacher(path: str | Path, env_id: str, trust_pickle: bool = False) -> Teacher:
    """Load a saved PPO teacher (``P.json`` + ``P.safetensors``; SB3's ``P.zip``, a pickle,
    only with ``trust_pickle``), refusing (one line) a file that is not one or does not fit."""
    from trainer.library.graph.build import check_fits
    from trainer.library.graph.graph_spec import UnitSpec
    from trainer.library.run_files import PickleRefused, load_policy, policy_files

    path = Path(path)
    if not any(p.is_file() for p in policy_files(path)):
        raise FileNotFoundError(f"--teacher={str(path)!r}: no such file")
    env = make_env(env_id)
    try:
        spec = UnitSpec("teacher", kind="sb3", options={"path": path.name})
        try:
            check_fits(spec, path.parent, env, env_id, trust_pickle=trust_pickle)
        except PickleRefused as exc:
            raise PickleRefused(f"--teacher={str(path)!r}: {str(exc).split(': ', 1)[-1]}") \
                from None
        except ValueError as exc:
            raise ValueError(f"--teacher={str(path)!r}: {str(exc).split(': ', 1)[-1]}") from None
    finally:
        env.close()
    try:
        model = load_policy(path, trust_pickle=trust_pickle, algo="PPO")
    except Exception as exc:  # noqa: BLE001 - any failure means the file is not a PPO model
        raise ValueError(f"--teacher={str(path)!r}: not a Stable-Baselines3 PPO model "
                         f"({type(exc).__name__}: {exc})") from None
    return Teacher(model)


class Teacher:
    """A loaded SB3 teacher as torch functions of raw uint8 observation batches (B, 7, 7, 3)."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.policy = model.policy.eval()
        self.n_actions = int(model.action_space.n)

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """log pi_T(.|o) for a float batch of raw codes (differentiable in ``obs``)."""
        return torch.log_softmax(self.policy.get_distribution(obs).distribution.logits, -1)

    def hidden(self, obs: torch.Tensor) -> torch.Tensor:
        """The 64-unit features the heads read."""
        return self.policy.extract_features(obs)

    @torch.no_grad()
    def batch(self, obs: np.ndarray, size: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        """(log-probabilities (N, A), hidden states (N, 64)) of a uint8 batch, in chunks."""
        logps, hids = [], []
        for i in range(0, len(obs), size):
            x = torch.as_tensor(obs[i:i + size], dtype=torch.float32)
            logps.append(self.log_probs(x).numpy())
            hids.append(self.hidden(x).numpy())
        return np.concatenate(logps), np.concatenate(hids)

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator) -> int:
        """Sample an action for one raw observation."""
        p = np.exp(self.log_probs(torch.as_tensor(obs[None], dtype=torch.float32))[0].numpy())
        return int(rng.choice(len(p), p=p / p.sum()))
