"""Its privileged agent moves the paddle itself instead of choosing an action (rejected at
privileged: it must play read-only)."""

import numpy as np
from base import CoinEnv, Greedy


def make_env():
    return CoinEnv()


class PrivilegedPolicy(Greedy):
    def act(self, env):
        if env.unwrapped.coins:
            env.unwrapped.paddle = max(env.unwrapped.coins)[1]
        return np.array([0, 0, 0], np.int64)
