"""The base environment as it is: accepted by every stage."""

from base import CoinEnv, Greedy


def make_env():
    return CoinEnv()


PrivilegedPolicy = Greedy
