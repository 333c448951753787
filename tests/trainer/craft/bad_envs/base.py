"""A small well-behaved environment of the fixed interface, which each bad environment here
breaks in one way: coins fall down 12 rows of 8 columns, the paddle (arrow left/right) catches
them (+1); a missed coin ends the episode; truncated after 150 steps. Its privileged agent
moves under the lowest coin. The tests copy this file beside each bad ``env.py``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ROWS, COLS, CELL = 12, 8, 7
STEP_CAP = 150


class CoinEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (84, 84, 3), np.uint8)
        self.action_space = gym.spaces.MultiDiscrete([5, 2, 2])
        self.render_mode = "rgb_array"
        self.paddle = COLS // 2
        self.coins: list[list[int]] = []
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.paddle, self.coins, self.t = COLS // 2, [], 0
        self._spawn(force=True)
        return self._frame(), {}

    def _spawn(self, force: bool = False) -> None:
        if force or self.np_random.random() < 0.3:
            self.coins.append([0, int(self.np_random.integers(COLS))])

    def step(self, action):
        arrow = int(action[0])
        self.t += 1
        if arrow == 3:
            self.paddle = max(0, self.paddle - 1)
        elif arrow == 4:
            self.paddle = min(COLS - 1, self.paddle + 1)
        reward, terminated = 0.0, False
        for coin in self.coins:
            coin[0] += 1
        for coin in [c for c in self.coins if c[0] >= ROWS - 1]:
            self.coins.remove(coin)
            if coin[1] == self.paddle:
                reward += 1.0
            else:
                terminated = True
        self._spawn()
        truncated = not terminated and self.t >= STEP_CAP
        return self._frame(), reward, terminated, truncated, {}

    def _frame(self) -> np.ndarray:
        f = np.zeros((84, 84, 3), np.uint8)
        f[:, COLS * CELL:] = 40
        for r, c in self.coins:
            f[r * CELL:(r + 1) * CELL, c * CELL:(c + 1) * CELL] = (250, 210, 40)
        f[(ROWS - 1) * CELL:, self.paddle * CELL:(self.paddle + 1) * CELL] = (80, 160, 255)
        return f

    def render(self):
        return self._frame()


class Greedy:
    """Moves under the lowest coin (reads the state, never changes it)."""

    def act(self, env) -> np.ndarray:
        e = env.unwrapped
        if not e.coins:
            return np.array([0, 0, 0], np.int64)
        target = max(e.coins)[1]
        arrow = 4 if target > e.paddle else 3 if target < e.paddle else 0
        return np.array([arrow, 0, 0], np.int64)
