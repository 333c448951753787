"""PPO with a privileged critic: the actor sees only pixels, the value network the true state.

``pinfactory train --critic state`` trains on observations ``{"pixels": frames, "state": s}``
(`StateAndPixels`): the actor (MiniConv encoder + head + policy MLP) reads ``pixels`` only,
the critic (`StateFeatures` + value MLP) reads ``state`` only, so the advantages PPO's policy
gradient uses come from a value function that need not be learnt from pixels (asymmetric
actor-critic). Only the actor is deployed: `actor_model` copies its weights into the plain
pixel model `trainer.library.training.build_model` builds, and that model is saved as every run is
(``model.zip``, ``encoder.json``, weights), so ``export`` and ``serve`` take it unchanged; the
trained privileged policy is kept in ``train_state_policy.safetensors`` beside the optimizer
state, so ``--eval-every``, ``--checkpoint-every`` and ``--resume`` work as for a plain run
(`STATE_CRITIC`, a `trainer.library.training.ModelRecipe`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from trainer.lab.distillation.task_states import STATE_TEACHERS
from trainer.library.sb3_logs import without_stray_logs
from trainer.library.training import (
    ON_POLICY,
    ModelRecipe,
    algo_class,
    build_model,
    load_train_state,
    model_kwargs,
    run_training,
)

log = logging.getLogger(__name__)

CRITICS = ("pixels", "state")
PIXELS, STATE = "pixels", "state"


class StateAndPixels(gym.ObservationWrapper):
    """A pixel env's observation together with the true state: ``{"pixels", "state"}``.

    `state` maps the unwrapped environment to its state vector of length `size`
    (`trainer.lab.distillation.task_states.STATE_TEACHERS` hold one per task)."""

    def __init__(self, env: gym.Env, state: Any, size: int) -> None:
        super().__init__(env)
        self.state = state
        n = size
        self.observation_space = gym.spaces.Dict({
            PIXELS: env.observation_space,
            STATE: gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)})

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        return {PIXELS: observation, STATE: self.state(self.env.unwrapped)}


class PixelFeatures(BaseFeaturesExtractor):
    """The actor's extractor: ``extractor_class`` on the ``pixels`` entry alone."""

    def __init__(self, observation_space: gym.spaces.Dict, extractor_class: type,
                 **kwargs: Any) -> None:
        inner = extractor_class(observation_space[PIXELS], **kwargs)
        super().__init__(observation_space, inner.features_dim)
        self.inner = inner

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.inner(observations[PIXELS])


class StateFeatures(BaseFeaturesExtractor):
    """The critic's extractor: a linear layer and ReLU on the ``state`` entry alone."""

    def __init__(self, observation_space: gym.spaces.Dict, features_dim: int) -> None:
        super().__init__(observation_space, features_dim)
        self.linear = nn.Linear(observation_space[STATE].shape[0], features_dim)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.relu(self.linear(observations[STATE]))


class PrivilegedCriticPolicy(ActorCriticPolicy):
    """An actor-critic policy on ``{"pixels", "state"}`` whose actor extractor is
    ``features_extractor_class`` on the pixels and whose critic extractor is `StateFeatures`.

    SB3 builds the two extractors (``share_features_extractor=False``) by calling
    `make_features_extractor` twice: first the actor's, then the critic's."""

    def __init__(self, observation_space: gym.spaces.Dict, action_space: gym.Space,
                 lr_schedule: Any, **kwargs: Any) -> None:
        kwargs["share_features_extractor"] = False
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def make_features_extractor(self) -> BaseFeaturesExtractor:
        if getattr(self, "features_extractor", None) is None:  # the first call: the actor's
            return PixelFeatures(self.observation_space, self.features_extractor_class,
                                 **self.features_extractor_kwargs)
        return StateFeatures(self.observation_space, self.features_extractor.features_dim)


def check_critic(critic: str, cfg: Any) -> None:
    """One line naming the value and the limit for a critic `cfg` (a `TrainConfig`) cannot
    take."""
    if critic not in CRITICS:
        raise ValueError(f"critic = {critic!r}: must be one of {', '.join(CRITICS)}")
    if critic == "pixels":
        return
    if cfg.algo not in ON_POLICY:
        raise ValueError(f"--critic state: algo = {cfg.algo!r}: must be {' or '.join(ON_POLICY)} "
                         "(an actor-critic algorithm)")
    if cfg.task not in STATE_TEACHERS:
        raise ValueError(f"--critic state: task {cfg.task!r} exposes no state (tasks with one: "
                         f"{', '.join(STATE_TEACHERS)})")


def build_privileged_model(cfg: Any) -> Any:
    """An SB3 `cfg.algo` model on ``{"pixels", "state"}`` with `PrivilegedCriticPolicy` and the
    hyperparameters `trainer.library.training.build_model` gives the plain pixel model."""
    from stable_baselines3.common.env_util import make_vec_env

    from trainer.library.pixel_envs import make_pixel_env

    check_critic("state", cfg)
    cfg.validate()
    preprocess = cfg.preprocess()
    recipe = STATE_TEACHERS[cfg.task]
    size = recipe.state_size()

    def make() -> gym.Env:
        return StateAndPixels(make_pixel_env(cfg.task, preprocess=preprocess), recipe.state,
                              size)

    env = make_vec_env(make, n_envs=cfg.n_envs, seed=cfg.seed)
    return without_stray_logs(algo_class(cfg.algo)(PrivilegedCriticPolicy, env,
                                                   **model_kwargs(cfg, env)))


def actor_model(privileged: Any, cfg: Any) -> Any:
    """The plain pixel model of `cfg` carrying ``privileged``'s actor: its extractor, policy
    MLP, action net (and log std). Its own critic stays as built (untrained): only the actor
    acts on the device and the server. Built once per privileged model (its environments
    too) and refreshed on every later call: a run asks at each evaluation and checkpoint."""
    plain = getattr(privileged, "_deployed_actor", None)
    if plain is None:
        plain = privileged._deployed_actor = build_model(cfg)
    src, dst = privileged.policy, plain.policy
    dst.features_extractor.load_state_dict(src.pi_features_extractor.inner.state_dict())
    dst.mlp_extractor.policy_net.load_state_dict(src.mlp_extractor.policy_net.state_dict())
    dst.action_net.load_state_dict(src.action_net.state_dict())
    if hasattr(src, "log_std"):
        dst.log_std.data.copy_(src.log_std.data)
    plain.num_timesteps = privileged.num_timesteps
    plain.ep_info_buffer = privileged.ep_info_buffer
    return plain


#: `run_training`'s recipe for ``--critic state``: the privileged model is trained, its actor is
#: the run's policy, and the whole privileged policy is kept in train_state_policy.safetensors.
STATE_CRITIC = ModelRecipe(build_privileged_model, actor_model, {"critic": STATE})


def train_with_critic(cfg: Any, force: bool = True, critic: str = "pixels",
                      resume: bool = False) -> tuple[Any, Path]:
    """`trainer.library.training.train` with the critic chosen; returns the model and the output
    directory. ``critic="pixels"`` is the plain run; ``"state"`` trains PPO/A2C with the
    privileged critic and returns and saves the plain pixel model carrying its actor (the whole
    privileged policy in ``train_state_policy.safetensors``, which `load_privileged` reads).
    Evaluations, checkpoints and `resume` are `run_training`'s, for either critic."""
    cfg.validate()
    check_critic(critic, cfg)
    result = run_training(cfg, force, resume, None if critic == PIXELS else STATE_CRITIC)
    return result.model, result.out


def load_privileged(run: str | Path, cfg: Any) -> Any:
    """The privileged model of a ``--critic state`` run (or checkpoint) directory: built from
    `cfg` (the run's config) with its weights, optimizer and counters as saved."""
    model = build_privileged_model(cfg)
    load_train_state(model, run)
    return model
