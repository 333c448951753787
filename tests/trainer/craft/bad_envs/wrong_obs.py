"""Declares the right spaces but returns float32 observations (rejected at api)."""

import numpy as np
from base import CoinEnv, Greedy


class FloatObs(CoinEnv):
    def _frame(self):
        return super()._frame().astype(np.float32) / 255.0


def make_env():
    return FloatObs()


PrivilegedPolicy = Greedy
