"""Three network namespaces for a device behind NAT: the device and the policy server each
reach only the hub, on a veth pair of their own; the hub's namespace forwards nothing, so the
device and the server cannot reach each other and nothing outside can reach the device.
Needs root (``ip``). Used by the NEXUS tests. Built from the pieces of `trainer.library.net.netns`.

    with HubNetns() as net:
        hub = Hub(HubConfig(host="0.0.0.0", ...), wrap=lambda argv: net.exec_in("hub", argv))
        subprocess.run(net.exec_in("device", [...]))   # connects to net.hub_address("device")
"""

from __future__ import annotations

from collections.abc import Sequence

from trainer.library.net.netns import (
    NetnsUnavailable,
    add_namespace,
    add_veth,
    attach,
    delete,
    list_namespaces,
    ns_exec,
    run,
)

PREFIX = "pfnexus"
SIDES = ("device", "server")
# Each side's /30: (the hub's end, the side's end).
LINKS = {"device": ("10.213.8.1", "10.213.8.2"), "server": ("10.213.8.5", "10.213.8.6")}
PREFIX_LEN = 30

__all__ = ["HubNetns", "NetnsUnavailable"]


class HubNetns:
    """The hub's, the device's and the server's namespaces; a context manager that cleans up."""

    def __init__(self, prefix: str = PREFIX) -> None:
        self.prefix = prefix
        self.ns = {"hub": f"{prefix}-hub", "device": f"{prefix}-dev", "server": f"{prefix}-srv"}
        self._created = False

    def hub_address(self, side: str) -> str:
        """The hub's address as ``side`` reaches it."""
        return LINKS[side][0]

    def address(self, side: str) -> str:
        """``side``'s own address."""
        return LINKS[side][1]

    def exec_in(self, where: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace ``where`` (hub, device or server)."""
        return ns_exec(self.ns[where], argv)

    def _veth(self, side: str) -> tuple[str, str]:
        return f"{self.prefix}-h{side[0]}", f"{self.prefix}-{side[0]}"

    def remove_stale(self) -> None:
        """Delete namespaces and interfaces an earlier (killed) run left."""
        delete([ns for ns in list_namespaces() if ns in self.ns.values()],
               [self._veth(side)[0] for side in SIDES])

    def create(self) -> None:
        self.remove_stale()
        self._created = True
        try:
            for ns in self.ns.values():
                add_namespace(ns)
            run(self.exec_in("hub", ["sysctl", "-qw", "net.ipv4.ip_forward=0"]))
            for side in SIDES:
                hub_end, side_end = self._veth(side)
                add_veth(hub_end, side_end)
                for iface, where, addr in ((hub_end, "hub", LINKS[side][0]),
                                           (side_end, side, LINKS[side][1])):
                    attach(iface, self.ns[where], addr, PREFIX_LEN)
        except NetnsUnavailable:
            self.close()
            raise

    def close(self) -> None:
        if not self._created:
            return
        delete(self.ns.values())
        self._created = False

    def __enter__(self) -> HubNetns:
        self.create()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
