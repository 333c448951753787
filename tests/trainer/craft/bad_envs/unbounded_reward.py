"""A reward that grows without bound, 10**t (rejected at invariants: reward)."""

from base import CoinEnv, Greedy


class Unbounded(CoinEnv):
    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        return obs, float(10 ** self.t), term, trunc, info


def make_env():
    return Unbounded()


PrivilegedPolicy = Greedy
