"""Never terminates or truncates (rejected at invariants: termination)."""

from base import CoinEnv, Greedy


class NoEnd(CoinEnv):
    def step(self, action):
        obs, r, _, _, info = super().step(action)
        return obs, r, False, False, info


def make_env():
    return NoEnd()


PrivilegedPolicy = Greedy
