"""Hangs: its third step never returns (rejected at api: timeout)."""

from base import CoinEnv, Greedy


class Hang(CoinEnv):
    def step(self, action):
        if self.t >= 2:
            while True:
                pass
        return super().step(action)


def make_env():
    return Hang()


PrivilegedPolicy = Greedy
