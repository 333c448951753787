"""Allocates 8 GiB when it is made (rejected at load: memory)."""

from base import CoinEnv, Greedy


def make_env():
    hoard = bytearray(8 << 30)
    return CoinEnv() if hoard else None


PrivilegedPolicy = Greedy
