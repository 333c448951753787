"""Prioritised n-step replay for the pixel DQN of `trainer.lab.craft.dqn` (thesis §6.5.1).

- `SumTree`: a binary tree of priorities whose root is their sum; sampling a value in
  ``[0, total)`` descends to the leaf whose prefix interval holds it, so a leaf is drawn with
  probability proportional to its priority (Schaul et al., 2016, proportional variant).
- `NStepAccumulator`: turns the stream of one-step transitions of an episode into n-step ones,
  ``(o_t, a_t, R_t = sum_{k<m} gamma^k r_{t+k}, o_{t+m}, terminated, gamma^m)`` with ``m = n``,
  or fewer where the episode ends first; a truncated episode bootstraps from its last
  observation, a terminated one does not.
- `PrioritizedReplay`: uint8 observation storage, new transitions at the largest priority seen,
  importance weights ``(N P(i))^-beta / max``. Transitions seeded before online learning can be
  kept for good (`keep_current`): the ring of online transitions then overwrites only what came
  after them, so the privileged demonstrations stay in every later minibatch's reach.

Actions are stored flat (one of the 20 chords of `trainer.lab.craft.dqn.flatten_action`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from trainer.lab.craft.interface import OBSERVATION_SHAPE


class SumTree:
    """Priorities of ``capacity`` leaves with O(log n) update and proportional sampling."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity}: must be at least 1")
        self.capacity = capacity
        self.leaves = 1 << max(capacity - 1, 0).bit_length()
        self.depth = self.leaves.bit_length() - 1
        self.tree = np.zeros(2 * self.leaves, dtype=np.float64)

    @property
    def total(self) -> float:
        """The sum of all priorities."""
        return float(self.tree[1])

    def get(self, indices: np.ndarray) -> np.ndarray:
        """The priorities at leaf `indices`."""
        return self.tree[self.leaves + np.asarray(indices, dtype=np.int64)]

    def update(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of leaf `indices` (non-negative, finite) and their ancestors."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        p = np.asarray(priorities, dtype=np.float64).ravel()
        if idx.shape != p.shape:
            raise ValueError(f"indices {idx.shape} and priorities {p.shape} differ in shape")
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise ValueError(f"index out of range 0..{self.capacity - 1}: {idx.min()}..{idx.max()}")
        if not np.all(np.isfinite(p)) or np.any(p < 0):
            raise ValueError("priorities must be finite and non-negative")
        node = idx + self.leaves
        self.tree[node] = p  # a repeated index keeps its last priority
        node = np.unique(node // 2)
        while node.size and node[0] >= 1:
            self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1]
            if node[0] == 1:
                break
            node = np.unique(node // 2)

    def find(self, values: np.ndarray) -> np.ndarray:
        """The leaf whose prefix interval ``[sum_{j<i} p_j, sum_{j<=i} p_j)`` holds each value."""
        v = np.asarray(values, dtype=np.float64).copy()
        node = np.ones(v.shape, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * node
            right = v >= self.tree[left]
            v -= np.where(right, self.tree[left], 0.0)
            node = left + right
        leaf = node - self.leaves
        # Rounding can step past the last positive leaf; take the nearest positive one before.
        bad = (leaf >= self.capacity) | (self.tree[np.minimum(node, 2 * self.leaves - 1)] <= 0)
        if np.any(bad):
            positive = np.flatnonzero(self.tree[self.leaves:self.leaves + self.capacity] > 0)
            pos = np.searchsorted(positive, leaf[bad], side="right") - 1
            leaf[bad] = positive[np.clip(pos, 0, len(positive) - 1)]
        return leaf

    def sample(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        """`batch` leaves drawn proportionally to priority, one from each of `batch` equal
        strata of ``[0, total)``."""
        total = self.total
        if total <= 0:
            raise ValueError("cannot sample: every priority is zero")
        values = (np.arange(batch) + rng.random(batch)) * (total / batch)
        return self.find(np.minimum(values, np.nextafter(total, 0)))


@dataclass
class NStep:
    """One n-step transition: `ret` is the discounted reward sum, `discount` is gamma^m of the
    bootstrap from `next_obs` (zeroed by `terminated`)."""

    obs: np.ndarray
    action: int
    ret: float
    next_obs: np.ndarray
    terminated: bool
    discount: float


class NStepAccumulator:
    """One-step transitions of an episode in, n-step transitions out (see the module doc)."""

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n_step = {n}: must be at least 1")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma = {gamma}: must be within [0, 1]")
        self.n = n
        self.gamma = gamma
        self._queue: deque[tuple[np.ndarray, int, float]] = deque()

    def _emit(self, next_obs: np.ndarray, terminated: bool) -> NStep:
        obs, action, _ = self._queue[0]
        ret = sum(self.gamma ** k * r for k, (_, _, r) in enumerate(self._queue))
        out = NStep(obs, action, float(ret), next_obs, bool(terminated),
                    float(self.gamma ** len(self._queue)))
        self._queue.popleft()
        return out

    def push(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray,
             terminated: bool, truncated: bool) -> list[NStep]:
        """Add one step; the n-step transitions it completes (all pending ones at an end)."""
        self._queue.append((obs, int(action), float(reward)))
        out = []
        if len(self._queue) == self.n:
            out.append(self._emit(next_obs, terminated))
        if terminated or truncated:
            while self._queue:
                out.append(self._emit(next_obs, terminated))
        return out

    def reset(self) -> None:
        """Drop pending steps (an episode abandoned mid-way, e.g. at a curriculum rotation)."""
        self._queue.clear()


@dataclass
class ReplayBatch:
    """A sampled minibatch: leaf `indices` (for `update_priorities`), importance `weights`."""

    indices: np.ndarray
    obs: np.ndarray
    action: np.ndarray
    ret: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    discount: np.ndarray
    weights: np.ndarray


class PrioritizedReplay:
    """Proportional prioritised replay of n-step transitions (see the module doc).

    Storage is allocated once for `capacity` transitions; its pages are touched only as they
    fill, so a generous capacity costs memory only when used.
    """

    def __init__(self, capacity: int, alpha: float = 0.6, eps: float = 1e-3,
                 obs_shape: tuple[int, ...] = OBSERVATION_SHAPE) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity = {capacity}: must be at least 1")
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"per_alpha = {alpha}: must be within [0, 1]")
        self.capacity = capacity
        self.alpha = alpha
        self.eps = eps
        self.obs = np.empty((capacity, *obs_shape), dtype=np.uint8)
        self.next_obs = np.empty((capacity, *obs_shape), dtype=np.uint8)
        self.action = np.zeros(capacity, dtype=np.int64)
        self.ret = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.discount = np.zeros(capacity, dtype=np.float32)
        self.seeded = np.zeros(capacity, dtype=bool)
        self.tree = SumTree(capacity)
        self.size = 0
        self.kept = 0  # the first `kept` slots are never overwritten
        self._next = 0
        self.max_priority = 1.0

    def __len__(self) -> int:
        return self.size

    def add(self, t: NStep, seeded: bool = False) -> int:
        """Store `t` at the largest priority so far; its slot."""
        if self.kept >= self.capacity:
            raise ValueError(f"replay capacity = {self.capacity}: all of it holds kept "
                             "transitions; raise it")
        i = self._next
        self.obs[i] = t.obs
        self.next_obs[i] = t.next_obs
        self.action[i] = t.action
        self.ret[i] = t.ret
        self.terminated[i] = t.terminated
        self.discount[i] = t.discount
        self.seeded[i] = seeded
        self.tree.update(np.array([i]), np.array([self.max_priority]))
        self.size = max(self.size, i + 1)
        self._next = i + 1 if i + 1 < self.capacity else self.kept
        return i

    def keep_current(self) -> None:
        """Keep every transition stored so far for good (the seeded demonstrations)."""
        self.kept = self.size
        self._next = self.size if self.size < self.capacity else self.kept

    def sample(self, batch: int, rng: np.random.Generator, beta: float) -> ReplayBatch:
        """A minibatch drawn proportionally to priority^alpha, with importance weights."""
        if self.size == 0:
            raise ValueError("cannot sample an empty replay")
        idx = self.tree.sample(batch, rng)
        p = self.tree.get(idx) / self.tree.total
        w = (self.size * p) ** (-beta)
        w = (w / w.max()).astype(np.float32)
        return ReplayBatch(idx, self.obs[idx], self.action[idx], self.ret[idx],
                           self.next_obs[idx], self.terminated[idx], self.discount[idx], w)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """New priorities ``(|td| + eps)^alpha`` for the sampled `indices`."""
        p = (np.abs(np.asarray(td_errors, dtype=np.float64)) + self.eps) ** self.alpha
        self.max_priority = max(self.max_priority, float(p.max(initial=0.0)))
        self.tree.update(indices, p)
