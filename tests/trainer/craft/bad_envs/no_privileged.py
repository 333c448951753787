"""A good environment with no PrivilegedPolicy (rejected at privileged: no agent)."""

from base import CoinEnv


def make_env():
    return CoinEnv()
