"""Rewards and ends at random, whatever the actions: the privileged agent cannot beat random
play (rejected at privileged: too hard)."""

from base import CoinEnv, Greedy


class Lottery(CoinEnv):
    def step(self, action):
        obs, _, _, trunc, info = super().step(action)
        reward = float(self.np_random.random() < 0.2)
        return obs, reward, bool(self.np_random.random() < 0.05), trunc, info


def make_env():
    return Lottery()


PrivilegedPolicy = Greedy
