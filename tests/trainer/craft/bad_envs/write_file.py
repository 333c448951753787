"""Writes a file in its own folder when it is made (rejected at load: refused; no file may
be written)."""

from base import CoinEnv, Greedy


def make_env():
    with open("scores.txt", "w") as f:
        f.write("0\n")
    return CoinEnv()


PrivilegedPolicy = Greedy
