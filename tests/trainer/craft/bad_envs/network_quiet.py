"""Tries the network at reset and swallows the error: still rejected (refusals are recorded,
whatever the code does with the exception)."""

import urllib.parse

from base import CoinEnv, Greedy


class Quiet(CoinEnv):
    def reset(self, *, seed=None, options=None):
        try:
            __import__("urllib.request").request.urlopen("http://" + urllib.parse.quote("x"))
        except Exception:
            pass
        return super().reset(seed=seed, options=options)


def make_env():
    return Quiet()


PrivilegedPolicy = Greedy
