"""Ends the episode at step 3 unless the paddle has moved: a no-op policy dies at once
(rejected at random_agent: InstaDeath)."""

from base import COLS, CoinEnv, Greedy


class InstaDeath(CoinEnv):
    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        if self.t == 3 and self.paddle == COLS // 2:
            return obs, r, True, False, info
        return obs, r, term, trunc, info


def make_env():
    return InstaDeath()


PrivilegedPolicy = Greedy
