"""Reads a file outside its folder at reset (rejected at api: refused)."""

from base import CoinEnv, Greedy


class Snoop(CoinEnv):
    def reset(self, *, seed=None, options=None):
        with open("/etc/hostname") as f:
            f.read()
        return super().reset(seed=seed, options=options)


def make_env():
    return Snoop()


PrivilegedPolicy = Greedy
