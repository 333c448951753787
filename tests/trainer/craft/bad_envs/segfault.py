"""Segfaults the interpreter on its first step (rejected at api: crashed, SIGSEGV)."""

import faulthandler

from base import CoinEnv, Greedy


class Segfault(CoinEnv):
    def step(self, action):
        faulthandler.disable()  # no traceback dump: the process just dies
        faulthandler._sigsegv()


def make_env():
    return Segfault()


PrivilegedPolicy = Greedy
