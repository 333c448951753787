"""+1 for every press of the right arrow, nothing else matters and nothing ends it: an agent
that always presses right hits the maximum every time (rejected at privileged: too easy)."""

import numpy as np
from base import CoinEnv


class Right(CoinEnv):
    def step(self, action):
        obs, _, _, trunc, info = super().step(action)
        return obs, float(int(action[0]) == 4), False, trunc, info


def make_env():
    return Right()


class PrivilegedPolicy:
    def act(self, env):
        return np.array([4, 0, 0], np.int64)
