"""Draws its coins from the process-wide `random` module, not the seeded ``np_random``: the
same seed and actions give another episode (rejected at determinism)."""

import random

from base import COLS, CoinEnv, Greedy


class Unseeded(CoinEnv):
    def _spawn(self, force=False):
        if force or random.random() < 0.3:
            self.coins.append([0, random.randrange(COLS)])


def make_env():
    return Unseeded()


PrivilegedPolicy = Greedy
