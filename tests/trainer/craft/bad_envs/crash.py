"""Raises in step (rejected at api: raised)."""

from base import CoinEnv, Greedy


class Crash(CoinEnv):
    def step(self, action):
        return super().step(action) if self.t < 2 else 1 / 0


def make_env():
    return Crash()


PrivilegedPolicy = Greedy
