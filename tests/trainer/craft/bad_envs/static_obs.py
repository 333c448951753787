"""Shows the same black frame whatever happens (rejected at invariants: observations)."""

import numpy as np
from base import CoinEnv, Greedy


class Static(CoinEnv):
    def _frame(self):
        return np.zeros((84, 84, 3), np.uint8)


def make_env():
    return Static()


PrivilegedPolicy = Greedy
