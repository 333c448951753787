"""Returns a NaN reward at its fifth step (rejected at invariants: reward)."""

from base import CoinEnv, Greedy


class NanReward(CoinEnv):
    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        return obs, float("nan") if self.t == 5 else r, term, trunc, info


def make_env():
    return NanReward()


PrivilegedPolicy = Greedy
