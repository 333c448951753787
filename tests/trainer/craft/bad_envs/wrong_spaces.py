"""64x64 observations and Discrete(5) actions (rejected at api: spaces)."""

import gymnasium as gym
import numpy as np
from base import CoinEnv, Greedy


class WrongSpaces(CoinEnv):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)


def make_env():
    return WrongSpaces()


PrivilegedPolicy = Greedy
