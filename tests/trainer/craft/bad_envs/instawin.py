"""+1 every step whatever the action, and no way to lose: random play scores as much as the
privileged agent (rejected at random_agent: InstaWin)."""

from base import CoinEnv, Greedy


class InstaWin(CoinEnv):
    def step(self, action):
        obs, _, _, trunc, info = super().step(action)
        return obs, 1.0, False, trunc, info


def make_env():
    return InstaWin()


PrivilegedPolicy = Greedy
