"""The pixel DQN of the generalisation study (thesis §6.5.1), written here compactly.

Double DQN (the online network picks the next action, the target network values it), Duelling
heads (``Q = V + A - mean(A)``), proportional prioritised replay with importance weights, n-step
returns (n = 3, gamma = 0.99), epsilon-greedy annealed linearly (1.0 -> 0.1), Adam (3e-4), one
gradient update every 4 environment steps and a hard target sync every `target_sync` updates.
Stable-Baselines3's DQN has none of double, duelling, prioritised or n-step, and sb3-contrib
has no DQN variant with all four together, so the learner is this module and
`trainer.lab.craft.replay`.

Observations are the fixed interface's 84x84x3 uint8 frames (one frame, no stack); the
encoder is the project's MiniConv (`trainer.library.extractor.MiniConvExtractor`, preset
miniconv-4: the device part and its head) or SB3's NatureCNN. The
``MultiDiscrete([5, 2, 2])`` action is one of 20 flat actions (`flatten_action`,
`unflatten_action`).

The protocol around it: `seed_replay` puts privileged rollouts
(`trainer.lab.craft.privileged_rollouts.
Transitions`) into the replay as n-step transitions kept for good; `DQNAgent.pretrain` takes
gradient steps on that replay alone (TD loss only, no margin loss, as the thesis); `train_online`
then plays a curriculum cycling through the training environments, `steps_per_env` steps on
each before rotating. Weights are saved as safetensors beside a JSON manifest (`save_agent`,
`load_agent`), never pickle.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from trainer.lab.craft.interface import ACTION_NVEC, MAX_STEPS, OBSERVATION_SHAPE
from trainer.lab.craft.replay import NStepAccumulator, PrioritizedReplay

N_ACTIONS = int(np.prod(ACTION_NVEC))
ENCODERS = ("miniconv", "nature")
FORMAT = "pinfactory-craft-dqn"
VERSION = 1


def flatten_action(action: np.ndarray | Sequence[int]) -> int:
    """(arrow, A, B) within ``ACTION_NVEC`` -> its index in 0..19 (row-major)."""
    a = np.asarray(action, dtype=np.int64).reshape(-1)
    if a.shape != (len(ACTION_NVEC),) or np.any(a < 0) or np.any(a >= np.array(ACTION_NVEC)):
        raise ValueError(f"action = {a.tolist()}: must be 3 integers below {list(ACTION_NVEC)}")
    return int(np.ravel_multi_index(tuple(a), ACTION_NVEC))


def flatten_actions(actions: np.ndarray) -> np.ndarray:
    """(N, 3) chords -> (N,) flat indices (see `flatten_action`)."""
    a = np.asarray(actions, dtype=np.int64)
    if a.ndim != 2 or a.shape[1] != len(ACTION_NVEC) or np.any(a < 0) \
            or np.any(a >= np.array(ACTION_NVEC)):
        raise ValueError(f"actions: expected (N, 3) integers below {list(ACTION_NVEC)}, "
                         f"got shape {a.shape}")
    return np.ravel_multi_index(tuple(a.T), ACTION_NVEC).astype(np.int64)


def unflatten_action(index: int) -> np.ndarray:
    """A flat index in 0..19 -> the (3,) int64 chord (the inverse of `flatten_action`)."""
    if not 0 <= int(index) < N_ACTIONS:
        raise ValueError(f"action index = {index}: must be within 0..{N_ACTIONS - 1}")
    return np.array(np.unravel_index(int(index), ACTION_NVEC), dtype=np.int64)


@dataclass
class DQNConfig:
    """The learner's settings (thesis values where it states them)."""

    encoder: str = "miniconv"
    features_dim: int = 256
    hidden: int = 256
    gamma: float = 0.99
    n_step: int = 3
    lr: float = 3e-4
    batch_size: int = 32
    buffer_size: int = 100_000
    train_every: int = 4
    target_sync: int = 1000
    eps_start: float = 1.0
    eps_end: float = 0.1
    eps_anneal_steps: int = 10_000
    learning_starts: int = 0
    per_alpha: float = 0.6
    per_beta: float = 0.4
    per_beta_steps: int = 50_000
    max_grad_norm: float = 10.0
    first_conv: str = "auto"
    seed: int = 0

    def validate(self) -> None:
        """One ValueError naming the first bad field, its value and its limit."""
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder = {self.encoder!r}: must be one of {', '.join(ENCODERS)}")
        positive = ("features_dim", "hidden", "n_step", "batch_size", "buffer_size",
                    "train_every", "target_sync")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} = {getattr(self, name)}: must be at least 1")
        for name in ("gamma", "eps_start", "eps_end", "per_alpha", "per_beta"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} = {v}: must be within [0, 1]")
        if not self.lr > 0:
            raise ValueError(f"lr = {self.lr}: must be positive")
        for name in ("eps_anneal_steps", "learning_starts", "per_beta_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be at least 0")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DQNConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"DQN config: unknown field(s) {', '.join(unknown)}")
        cfg = cls(**data)
        cfg.validate()
        return cfg


def build_encoder(name: str, features_dim: int, first_conv: str = "auto") -> nn.Module:
    """The features extractor on (B, 3, 84, 84): MiniConv miniconv-4
    (`trainer.library.extractor.MiniConvExtractor`, uint8 bytes or byte / 255) or SB3's
    NatureCNN (byte / 255)."""
    from stable_baselines3.common.torch_layers import NatureCNN

    from trainer.library.extractor import MiniConvExtractor

    h, w, c = OBSERVATION_SHAPE
    space = gym.spaces.Box(0, 255, (c, h, w), np.uint8)
    if name == "miniconv":
        return MiniConvExtractor(space, preset="miniconv-4", features_dim=features_dim,
                                 first_conv=first_conv)
    if name == "nature":
        return NatureCNN(space, features_dim=features_dim)
    raise ValueError(f"encoder = {name!r}: must be one of {', '.join(ENCODERS)}")


class DuellingQNetwork(nn.Module):
    """(B, 84, 84, 3) uint8 -> (B, 20) Q values through an encoder and two streams."""

    def __init__(self, encoder: str = "miniconv", features_dim: int = 256, hidden: int = 256,
                 n_actions: int = N_ACTIONS, first_conv: str = "auto") -> None:
        super().__init__()
        self.features = build_encoder(encoder, features_dim, first_conv)
        self.takes_bytes = encoder == "miniconv"
        self.value = nn.Sequential(nn.Linear(features_dim, hidden), nn.ReLU(),
                                   nn.Linear(hidden, 1))
        self.advantage = nn.Sequential(nn.Linear(features_dim, hidden), nn.ReLU(),
                                       nn.Linear(hidden, n_actions))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """`obs`: (B, 84, 84, 3) uint8 frames."""
        x = obs.permute(0, 3, 1, 2)
        if not self.takes_bytes:  # MiniConv converts bytes inside its first (padded) copy
            x = x.float().div_(255.0)
        f = self.features(x)
        a = self.advantage(f)
        return self.value(f) + a - a.mean(dim=1, keepdim=True)


def double_dqn_target(next_q_online: torch.Tensor, next_q_target: torch.Tensor,
                      ret: torch.Tensor, discount: torch.Tensor,
                      terminated: torch.Tensor) -> torch.Tensor:
    """``R + gamma^m (1 - done) Q_target(s', argmax_a Q_online(s', a))`` per row."""
    best = next_q_online.argmax(dim=1, keepdim=True)
    value = next_q_target.gather(1, best).squeeze(1)
    return ret + discount * (1.0 - terminated.float()) * value


def linear_schedule(start: float, end: float, steps: int, t: int) -> float:
    """`start` -> `end` linearly over `steps`, then `end`."""
    if steps <= 0 or t >= steps:
        return end
    return start + (end - start) * t / steps


class DQNAgent:
    """The online and target networks, their optimiser and the update rule."""

    def __init__(self, config: DQNConfig | None = None) -> None:
        self.config = config or DQNConfig()
        self.config.validate()
        torch.manual_seed(self.config.seed)
        c = self.config
        self.online = DuellingQNetwork(c.encoder, c.features_dim, c.hidden,
                                       first_conv=c.first_conv)
        self.target = DuellingQNetwork(c.encoder, c.features_dim, c.hidden,
                                       first_conv=c.first_conv)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=c.lr)
        self.rng = np.random.default_rng(c.seed)
        self.updates = 0
        self.env_steps = 0

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """(B, 84, 84, 3) uint8 -> (B, 20) Q values of the online network."""
        with torch.no_grad():
            return self.online(torch.from_numpy(np.ascontiguousarray(obs))).numpy()

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        """The greedy flat actions for a batch of observations."""
        return self.q_values(obs).argmax(axis=1)

    def act(self, obs: np.ndarray, epsilon: float) -> int:
        """An epsilon-greedy flat action for one observation."""
        if self.rng.random() < epsilon:
            return int(self.rng.integers(N_ACTIONS))
        return int(self.greedy(obs[None])[0])

    def td_loss(self, batch: Any) -> tuple[torch.Tensor, np.ndarray]:
        """The importance-weighted Huber TD loss of a `ReplayBatch`, and its TD errors."""
        obs = torch.from_numpy(batch.obs)
        nxt = torch.from_numpy(batch.next_obs)
        q = self.online(obs).gather(1, torch.from_numpy(batch.action)[:, None]).squeeze(1)
        with torch.no_grad():
            target = double_dqn_target(self.online(nxt), self.target(nxt),
                                       torch.from_numpy(batch.ret),
                                       torch.from_numpy(batch.discount),
                                       torch.from_numpy(batch.terminated))
        td = target - q
        weights = torch.from_numpy(batch.weights)
        loss = (weights * nn.functional.smooth_l1_loss(q, target, reduction="none")).mean()
        return loss, td.detach().numpy()

    def update(self, replay: PrioritizedReplay) -> float:
        """One gradient step on a prioritised minibatch; new priorities; a target sync on
        schedule. The loss."""
        c = self.config
        beta = linear_schedule(c.per_beta, 1.0, c.per_beta_steps, self.updates)
        batch = replay.sample(c.batch_size, self.rng, beta)
        loss, td = self.td_loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.online.parameters(), c.max_grad_norm)
        self.optimizer.step()
        replay.update_priorities(batch.indices, td)
        self.updates += 1
        if self.updates % c.target_sync == 0:
            self.sync_target()
        return float(loss.item())

    def sync_target(self) -> None:
        """Copy the online weights to the target network."""
        self.target.load_state_dict(self.online.state_dict())

    def pretrain(self, replay: PrioritizedReplay, updates: int,
                 log: Callable[[str], None] | None = None) -> list[float]:
        """`updates` gradient steps sampling only `replay` (the seeded demonstrations): TD
        loss only. The losses, one per step."""
        losses = []
        t0 = time.perf_counter()
        for i in range(updates):
            losses.append(self.update(replay))
            if log and (i + 1) % max(updates // 4, 1) == 0:
                log(f"pretrain {i + 1}/{updates}: loss {np.mean(losses[-100:]):.4f} "
                    f"({time.perf_counter() - t0:.0f} s)")
        return losses


def seed_replay(replay: PrioritizedReplay, transitions: Any, n_step: int, gamma: float) -> int:
    """Add recorded one-step `transitions`
    (a `trainer.lab.craft.privileged_rollouts.Transitions`) as
    n-step transitions marked seeded; an episode ends at ``done`` (terminated: no bootstrap),
    at ``truncated`` or where the next record does not continue it (its observation is not
    this one's next observation), and at the last record. The count added."""
    obs, next_obs = transitions.obs, transitions.next_obs
    actions = flatten_actions(transitions.action)
    n = len(actions)
    truncated = getattr(transitions, "truncated", None)
    acc = NStepAccumulator(n_step, gamma)
    added = 0
    for i in range(n):
        done = bool(transitions.done[i])
        cut = i == n - 1 or (truncated is not None and bool(truncated[i])) or \
            (not done and not np.array_equal(next_obs[i], obs[i + 1]))
        for t in acc.push(obs[i], int(actions[i]), float(transitions.reward[i]), next_obs[i],
                          done, cut):
            replay.add(t, seeded=True)
            added += 1
    return added


@dataclass
class OnlineStats:
    """What `train_online` did."""

    steps: int = 0
    episodes: int = 0
    updates: int = 0
    seconds: float = 0.0
    episode_lengths: list[int] | None = None
    losses: list[float] | None = None


def train_online(agent: DQNAgent, replay: PrioritizedReplay,
                 make_envs: Sequence[Callable[[], gym.Env]], total_steps: int,
                 steps_per_env: int, seed: int = 0,
                 log: Callable[[str], None] | None = None) -> OnlineStats:
    """Online Double/Duelling DQN over a curriculum: the environments in a shuffled order,
    `steps_per_env` steps on each before rotating to the next (reshuffled each cycle), until
    `total_steps`. Episodes are reset with seeds drawn from `seed`; an update every
    ``train_every`` steps once ``learning_starts`` steps are played."""
    if not make_envs:
        raise ValueError("train_online: no training environments")
    if steps_per_env < 1:
        raise ValueError(f"steps_per_env = {steps_per_env}: must be at least 1")
    c = agent.config
    rng = np.random.default_rng(seed)
    acc = NStepAccumulator(c.n_step, c.gamma)
    stats = OnlineStats(episode_lengths=[], losses=[])
    t0 = time.perf_counter()
    order: list[int] = []
    last_log = t0
    while stats.steps < total_steps:
        if not order:
            order = list(rng.permutation(len(make_envs)))
        env = make_envs[order.pop(0)]()
        try:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            acc.reset()
            length = 0
            for _ in range(min(steps_per_env, total_steps - stats.steps)):
                eps = linear_schedule(c.eps_start, c.eps_end, c.eps_anneal_steps,
                                      agent.env_steps)
                a = agent.act(obs, eps)
                nxt, r, terminated, truncated, _ = env.step(unflatten_action(a))
                length += 1
                truncated = truncated or length >= MAX_STEPS
                for t in acc.push(obs, a, float(r), nxt, bool(terminated), bool(truncated)):
                    replay.add(t)
                agent.env_steps += 1
                stats.steps += 1
                if agent.env_steps % c.train_every == 0 and agent.env_steps >= c.learning_starts:
                    stats.losses.append(agent.update(replay))
                    stats.updates += 1
                if terminated or truncated:
                    stats.episodes += 1
                    stats.episode_lengths.append(length)
                    obs, _ = env.reset(seed=int(rng.integers(2**31)))
                    length = 0
                else:
                    obs = nxt
            if log and time.perf_counter() - last_log > 30:
                last_log = time.perf_counter()
                recent = stats.episode_lengths[-20:]
                log(f"online {stats.steps}/{total_steps} steps, {stats.episodes} episodes "
                    f"(mean length of the last {len(recent)}: "
                    f"{np.mean(recent) if recent else float('nan'):.1f}), "
                    f"{stats.steps / (last_log - t0):.0f} steps/s")
        finally:
            env.close()
    stats.seconds = time.perf_counter() - t0
    return stats


# ---------------------------------------------------------------- weights: safetensors + JSON


def save_agent(agent: DQNAgent, path: Path, meta: dict[str, Any] | None = None) -> Path:
    """The online network's weights at ``path.safetensors`` and a manifest at ``path.json``
    (format, config, the weights' SHA-256, `meta`); returns the manifest's path."""
    from safetensors.torch import save_file

    path = Path(path)
    weights = path.with_name(path.name + ".safetensors")
    manifest = path.with_name(path.name + ".json")
    state = {k: v.detach().contiguous().cpu() for k, v in agent.online.state_dict().items()}
    save_file(state, str(weights))
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    doc = {"format": FORMAT, "version": VERSION, "config": asdict(agent.config),
           "n_actions": N_ACTIONS, "action_nvec": list(ACTION_NVEC),
           "observation_shape": list(OBSERVATION_SHAPE), "weights": weights.name,
           "sha256": digest, "updates": agent.updates, "env_steps": agent.env_steps,
           "meta": meta or {}}
    manifest.write_text(json.dumps(doc, indent=2) + "\n")
    return manifest


def load_agent(path: Path) -> DQNAgent:
    """The agent saved at ``path`` (its ``.json`` manifest or the stem), weights checked
    against the manifest's hash."""
    from safetensors.torch import load_file

    from trainer.library.run_files import read_format_json

    path = Path(path)
    manifest = path if path.suffix == ".json" else path.with_name(path.name + ".json")
    doc = read_format_json(manifest, FORMAT, VERSION, "a craft DQN")
    weights = manifest.parent / str(doc.get("weights", ""))
    if weights.parent.resolve() != manifest.parent.resolve() or not weights.is_file():
        raise ValueError(f"{manifest}: weights {doc.get('weights')!r} not found beside it")
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    if digest != doc.get("sha256"):
        raise ValueError(f"{weights}: SHA-256 {digest[:12]}... differs from the manifest's "
                         f"{str(doc.get('sha256'))[:12]}...")
    agent = DQNAgent(DQNConfig.from_dict(dict(doc["config"])))
    state = load_file(str(weights))
    agent.online.load_state_dict(state)
    agent.sync_target()
    agent.updates = int(doc.get("updates", 0))
    agent.env_steps = int(doc.get("env_steps", 0))
    return agent
