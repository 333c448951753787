"""What every ENV-CRAFT environment meets, whatever generated it (thesis §6.3.1).

- observations: ``OBSERVATION_SHAPE`` uint8 RGB arrays, from ``reset`` and ``step``, and the
  same frame from ``render()`` (render mode ``"rgb_array"``);
- actions: ``MultiDiscrete(ACTION_NVEC)`` = (arrow: none/up/down/left/right, button A,
  button B), the device's `device.hid.mapping.KeyChordMapping`, so every environment is also a
  host the device can play through its HID keyboard;
- episodes: truncated at ``MAX_STEPS`` steps at the latest;
- the Gymnasium API, deterministic under ``reset(seed=...)``: the same seed and actions give
  the same observations, rewards and ends, byte for byte.

A candidate is a folder holding ``CANDIDATE_FILE`` (see `trainer.lab.craft.candidates`); a
procedural family is a `Family`, and its privileged agent a `PrivilegedPolicy`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

OBSERVATION_SHAPE = (84, 84, 3)
ACTION_NVEC = (5, 2, 2)
MAX_STEPS = 1000

CANDIDATE_FILE = "candidate.json"
CANDIDATE_FORMAT = "pinfactory-craft-candidate"
CANDIDATE_VERSION = 1


@runtime_checkable
class PrivilegedPolicy(Protocol):
    """An agent that reads the environment's internal state (never its pixels) and acts.

    It must not change the state it reads: it plays in a read-only capacity (thesis §6.4.1).
    """

    def act(self, env: gym.Env) -> np.ndarray:
        """The action, shape ``(3,)`` int64 within ``ACTION_NVEC``, for ``env``'s current state."""
        ...


@runtime_checkable
class Family(Protocol):
    """A procedural family: a parameter space sampled reproducibly, and its environments."""

    name: str

    def sample_params(self, rng: np.random.Generator) -> dict[str, Any]:
        """One variant's parameters (JSON-serialisable), drawn from ``rng`` alone."""
        ...

    def make_env(self, params: Mapping[str, Any]) -> gym.Env:
        """An environment meeting this module's interface for the variant ``params``."""
        ...

    def privileged_policy(self, params: Mapping[str, Any]) -> PrivilegedPolicy:
        """The variant's privileged agent."""
        ...
