"""Privileged rollouts (thesis §6.4.3): (rendered observation, action, reward, next
observation, done) tuples recorded from a policy, and their files.

A rollout file is a folder: ``transitions.safetensors`` holds each distinct frame once
(``frames``; a transition's next observation is the following transition's observation
within an episode) with per-transition indices into it, and ``manifest.json`` names the
format, the counts, the caller's ``meta`` and the SHA-256 of the tensors file, checked on
load. Nothing is a pickle.

``done`` is the environment's ``terminated`` (a true end, not bootstrapped); an episode cut
by truncation has ``done`` false and ``truncated`` true at its last transition, and the next
transition starts a new episode.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from bridge.secure_files import write_private
from trainer.lab.craft.families.base import check_action
from trainer.lab.craft.interface import ACTION_NVEC, OBSERVATION_SHAPE, PrivilegedPolicy
from trainer.library.run_files import read_format_json

FORMAT = "pinfactory-craft-rollouts"
VERSION = 1
MANIFEST = "manifest.json"
TENSORS = "transitions.safetensors"
MAX_TRANSITIONS = 10_000_000


@dataclass
class Transitions:
    """N recorded transitions: ``obs`` and ``next_obs`` (N, 84, 84, 3) uint8, ``action``
    (N, 3) int64, ``reward`` (N,) float32, ``done`` (N,) bool (terminated) and ``truncated``
    (N,) bool (the episode was cut by its step limit there)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    truncated: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.action)
        if self.truncated is None:
            self.truncated = np.zeros(n, dtype=bool)
        expect = {"obs": ((n, *OBSERVATION_SHAPE), np.uint8),
                  "next_obs": ((n, *OBSERVATION_SHAPE), np.uint8),
                  "action": ((n, len(ACTION_NVEC)), np.int64), "reward": ((n,), np.float32),
                  "done": ((n,), np.bool_), "truncated": ((n,), np.bool_)}
        for name, (shape, dtype) in expect.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
                got = (arr.shape, arr.dtype) if isinstance(arr, np.ndarray) else type(arr)
                raise ValueError(f"Transitions.{name}: {got}, expected shape {shape} "
                                 f"dtype {np.dtype(dtype).name}")

    def __len__(self) -> int:
        return len(self.action)


class RandomPolicy(PrivilegedPolicy):
    """Uniform random actions from its own seeded generator (the random baseline); it reads
    nothing of the environment."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, env: gym.Env) -> np.ndarray:
        return self.rng.integers(np.asarray(ACTION_NVEC)).astype(np.int64)


def record_rollouts(env: gym.Env, policy: PrivilegedPolicy, transitions: int,
                    seed: int) -> Transitions:
    """``transitions`` steps of ``policy`` on ``env``: reset with ``seed``, then reset (with no
    seed: the episode sequence follows from the first) at every episode's end."""
    if isinstance(transitions, bool) or not isinstance(transitions, int) or \
            not 1 <= transitions <= MAX_TRANSITIONS:
        raise ValueError(f"transitions = {transitions!r}: expected an integer "
                         f"1..{MAX_TRANSITIONS}")
    obs_arr = np.empty((transitions, *OBSERVATION_SHAPE), dtype=np.uint8)
    next_arr = np.empty_like(obs_arr)
    actions = np.empty((transitions, len(ACTION_NVEC)), dtype=np.int64)
    rewards = np.empty(transitions, dtype=np.float32)
    done = np.zeros(transitions, dtype=bool)
    truncated = np.zeros(transitions, dtype=bool)
    obs, _ = env.reset(seed=seed)
    for t in range(transitions):
        obs_arr[t] = _frame(obs)
        a = np.asarray(policy.act(env))
        check_action(a)
        obs, reward, terminated, trunc, _ = env.step(a)
        next_arr[t] = _frame(obs)
        actions[t] = a
        rewards[t] = reward
        done[t], truncated[t] = terminated, trunc and not terminated
        if (terminated or trunc) and t + 1 < transitions:
            obs, _ = env.reset()
    return Transitions(obs_arr, actions, rewards, next_arr, done, truncated)


def _frame(obs: Any) -> np.ndarray:
    arr = np.asarray(obs)
    if arr.shape != OBSERVATION_SHAPE or arr.dtype != np.uint8:
        raise ValueError(f"observation: shape {arr.shape} dtype {arr.dtype}, expected "
                         f"{OBSERVATION_SHAPE} uint8")
    return arr


def _dedup(t: Transitions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, obs index, next index): each next observation that is the following
    transition's observation is stored once."""
    n = len(t)
    frames: list[np.ndarray] = []
    obs_index = np.empty(n, dtype=np.int64)
    next_index = np.empty(n, dtype=np.int64)
    for i in range(n):
        if i and np.array_equal(t.obs[i], t.next_obs[i - 1]):
            obs_index[i] = next_index[i - 1]
        else:
            frames.append(t.obs[i])
            obs_index[i] = len(frames) - 1
        frames.append(t.next_obs[i])
        next_index[i] = len(frames) - 1
    stacked = np.stack(frames) if frames else np.empty((0, *OBSERVATION_SHAPE), np.uint8)
    return stacked, obs_index, next_index


def save_rollouts(path: Path, t: Transitions, meta: dict[str, Any]) -> Path:
    """Write ``t`` to the folder ``path`` (created; it must not hold a rollout file already):
    the tensors and a manifest with ``meta`` (JSON) and their SHA-256. Returns ``path``."""
    from safetensors.numpy import save

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if (path / MANIFEST).exists() or (path / TENSORS).exists():
        raise FileExistsError(f"{path}: already holds a rollout file ({MANIFEST}); "
                              "choose a new folder")
    frames, obs_index, next_index = _dedup(t)
    data = save({"frames": frames, "obs_index": obs_index, "next_index": next_index,
                 "action": t.action, "reward": t.reward, "done": t.done,
                 "truncated": t.truncated})
    write_private(path / TENSORS, data)
    manifest = {"format": FORMAT, "version": VERSION, "transitions": len(t),
                "frames": int(len(frames)), "tensors": TENSORS,
                "sha256": hashlib.sha256(data).hexdigest(), "meta": meta}
    write_private(path / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return path


def load_rollouts(path: Path) -> Transitions:
    """The transitions of the rollout folder ``path``; ValueError with one line if the
    manifest is not one, or the tensors' SHA-256 or shapes do not match it."""
    from safetensors.numpy import load

    path = Path(path)
    doc = read_format_json(path / MANIFEST, FORMAT, VERSION, "a rollout manifest")
    data = (path / TENSORS).read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if digest != doc.get("sha256"):
        raise ValueError(f"{path / TENSORS}: SHA-256 {digest[:16]}... does not match the "
                         f"manifest's {str(doc.get('sha256'))[:16]}...; the file was changed "
                         "or belongs to another manifest")
    try:
        arrays = load(data)
    except Exception as exc:  # noqa: BLE001 - any parse failure is a bad file
        raise ValueError(f"{path / TENSORS}: not a safetensors file ({exc})") from None
    need = ("frames", "obs_index", "next_index", "action", "reward", "done", "truncated")
    missing = [k for k in need if k not in arrays]
    if missing:
        raise ValueError(f"{path / TENSORS}: missing tensor {missing[0]!r}")
    frames = arrays["frames"]
    n = int(doc.get("transitions", -1))
    for name in ("obs_index", "next_index"):
        idx = arrays[name]
        if idx.shape != (n,) or (n and (idx.min() < 0 or idx.max() >= len(frames))):
            raise ValueError(f"{path / TENSORS}: {name} does not index {len(frames)} frames "
                             f"for {n} transitions")
    return Transitions(frames[arrays["obs_index"]], arrays["action"], arrays["reward"],
                       frames[arrays["next_index"]], arrays["done"], arrays["truncated"])


def load_meta(path: Path) -> dict[str, Any]:
    """The ``meta`` a rollout folder was saved with."""
    doc = read_format_json(Path(path) / MANIFEST, FORMAT, VERSION, "a rollout manifest")
    return dict(doc.get("meta") or {})
