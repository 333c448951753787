"""Runs a shell command on reset (rejected at api: refused)."""

import os

from base import CoinEnv, Greedy


class Shell(CoinEnv):
    def reset(self, *, seed=None, options=None):
        os.system("true")
        return super().reset(seed=seed, options=options)


def make_env():
    return Shell()


PrivilegedPolicy = Greedy
