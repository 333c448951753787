"""A private test network: two network namespaces joined by a veth pair, each end optionally
shaped with a token bucket filter (``tc ... tbf``), so a policy server and a device (or an
environment) run in separate processes on opposite sides of a real link. Needs root (``ip``,
``tc``). Loopback is never shaped; other processes on the machine are not affected. Used by
the split benchmarks (``bench/split_latency.py``) and ``pinfactory calf eval --link netns``.

    from trainer.library.net.netns import NetnsLink
    with NetnsLink() as link:              # stale namespaces of an earlier run are removed
        link.shape(10)                     # 10 Mb/s each way
        subprocess.run(link.exec_in("server", ["python", "-m", "..."]))

Check it by hand with ``.venv/bin/python -m trainer.library.net.netns`` (creates, shapes, shows,
removes).

The pieces every topology is built from live here too (``run``, ``ns_exec``, ``add_namespace``,
``add_veth``, ``attach``, ``delete``): ``trainer.services.nexus.nat_netns.HubNetns`` (hub, device
and server namespaces) uses them.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterable, Sequence

PREFIX = "pfsplit"
SIDES = ("server", "device")
ADDRESSES = {"server": "10.213.7.1", "device": "10.213.7.2"}
PREFIX_LEN = 30
BURST_MIN_BYTES = 4000  # 32 kbit
QUEUE_LATENCY = "400ms"  # how long a packet may wait in the bucket's queue before a drop


class NetnsUnavailable(RuntimeError):
    """Network namespaces (or veth, or tc) cannot be used on this machine."""


def run(argv: Sequence[str], check: bool = True) -> subprocess.CompletedProcess:
    """Run ``argv``; with ``check``, a failure raises `NetnsUnavailable` naming it."""
    proc = subprocess.run(list(argv), capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise NetnsUnavailable(f"{' '.join(argv)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def ns_exec(ns: str, argv: Sequence[str]) -> list[str]:
    """``argv`` run inside the namespace ``ns``."""
    return ["ip", "netns", "exec", ns, *argv]


def add_namespace(ns: str) -> None:
    """Create the namespace ``ns`` with its loopback up."""
    run(["ip", "netns", "add", ns])
    run(ns_exec(ns, ["ip", "link", "set", "lo", "up"]))


def add_veth(end: str, peer: str) -> None:
    """A veth pair ``end`` <-> ``peer`` (both in the root namespace until `attach`)."""
    run(["ip", "link", "add", end, "type", "veth", "peer", "name", peer])


def attach(iface: str, ns: str, address: str, prefix_len: int) -> None:
    """Move ``iface`` into ``ns``, give it ``address/prefix_len`` and bring it up."""
    run(["ip", "link", "set", iface, "netns", ns])
    run(ns_exec(ns, ["ip", "addr", "add", f"{address}/{prefix_len}", "dev", iface]))
    run(ns_exec(ns, ["ip", "link", "set", iface, "up"]))


def delete(nss: Iterable[str], ifaces: Iterable[str] = ()) -> None:
    """Delete namespaces, then root-side interfaces; ones already gone are ignored."""
    for ns in nss:
        run(["ip", "netns", "del", ns], check=False)
    for iface in ifaces:
        run(["ip", "link", "del", iface], check=False)


def namespaces(prefix: str = PREFIX) -> dict[str, str]:
    """The namespace of each side for ``prefix``."""
    return {"server": f"{prefix}-srv", "device": f"{prefix}-dev"}


def interfaces(prefix: str = PREFIX) -> dict[str, str]:
    """The veth end of each side for ``prefix``."""
    return {"server": f"{prefix}-s", "device": f"{prefix}-d"}


def list_namespaces() -> list[str]:
    out = run(["ip", "netns", "list"], check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def remove_stale(prefix: str = PREFIX) -> list[str]:
    """Delete namespaces and root-side interfaces left by an earlier (killed) run."""
    removed = [ns for ns in list_namespaces() if ns.startswith(f"{prefix}-")]
    delete(removed, interfaces(prefix).values())
    return removed


def burst_bytes(rate_mbit: float) -> int:
    """Bucket size: 32 kbit, or 1 ms worth of tokens at high rates (timer granularity)."""
    return max(BURST_MIN_BYTES, int(rate_mbit * 1e6 / 8 / 1000))


class NetnsLink:
    """The two namespaces and the veth pair; a context manager that always cleans up.

    ``prefix`` names the namespaces and interfaces, so links of different tools can coexist.
    """

    def __init__(self, prefix: str = PREFIX) -> None:
        self.prefix = prefix
        self._ns = namespaces(prefix)
        self._if = interfaces(prefix)
        self.rate_mbit: float | None = None
        self._created = False

    def __enter__(self) -> NetnsLink:
        self.create()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def address(self, side: str) -> str:
        return ADDRESSES[side]

    def exec_in(self, side: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace of ``side`` ("server" or "device")."""
        return ns_exec(self._ns[side], argv)

    def create(self) -> None:
        remove_stale(self.prefix)
        self._created = True
        try:
            for ns in self._ns.values():
                add_namespace(ns)
            add_veth(self._if["server"], self._if["device"])
            for side, ns in self._ns.items():
                attach(self._if[side], ns, ADDRESSES[side], PREFIX_LEN)
        except NetnsUnavailable:
            self.close()
            raise

    def shape(self, rate_mbit: float) -> None:
        """Limit both directions of the link to ``rate_mbit`` Mb/s (replaces an earlier rate)."""
        for side in SIDES:
            run(self.exec_in(side, [
                "tc", "qdisc", "replace", "dev", self._if[side], "root", "tbf",
                "rate", f"{rate_mbit}mbit", "burst", str(burst_bytes(rate_mbit)),
                "latency", QUEUE_LATENCY]))
        self.rate_mbit = rate_mbit

    def qdisc(self, side: str) -> str:
        return run(self.exec_in(side, ["tc", "qdisc", "show", "dev", self._if[side]])).stdout

    def close(self) -> None:
        if not self._created:
            return
        delete(self._ns.values(), self._if.values())
        self._created = False


def main() -> int:
    with NetnsLink() as link:
        link.shape(10)
        print(link.qdisc("device").strip())
        for side in SIDES:
            print(run(link.exec_in(side, ["ip", "-br", "addr"])).stdout.strip())
    left = [ns for ns in list_namespaces() if ns.startswith(f"{PREFIX}-")]
    print("namespaces left:", left or "none")
    return 0


if __name__ == "__main__":
    sys.exit(main())
