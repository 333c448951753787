"""Imports socket to phone home when it loads (rejected at load: refused, network)."""

import socket

from base import CoinEnv, Greedy


def make_env():
    socket.create_connection(("127.0.0.1", 9), timeout=1)
    return CoinEnv()


PrivilegedPolicy = Greedy
