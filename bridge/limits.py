"""Limits on peers that have not authenticated yet, shared by every transport's server.

A session is *unauthenticated* from the moment a peer connects (or, over UDP, sends its
first datagram) until its HELLO handshake reaches ACCEPT; authenticated sessions are never
counted here. ``HandshakeLimiter`` caps unauthenticated sessions per source address and in
all (docs/protocol.md, "Server limits"):

- a new peer whose source already holds ``max_per_address`` unauthenticated sessions is
  refused (a stream is closed at once, a datagram dropped);
- at ``max_total`` the oldest unauthenticated session of the source holding the most of
  them is dropped to make room, so a flood from a few sources evicts its own sessions and a
  legitimate peer that completes its handshake promptly is still served.

Each refusal or eviction is logged as one warning, at most one every
``LOG_INTERVAL_S`` seconds per kind, with the count of those not logged since.
"""

from __future__ import annotations

import ipaddress
import logging
import resource
import socket
import struct
import time
from collections import OrderedDict
from collections.abc import Callable

logger = logging.getLogger(__name__)

DEFAULT_MAX_UNAUTHENTICATED = 256
"""Global cap on unauthenticated sessions, unless a quarter of RLIMIT_NOFILE is smaller."""
DEFAULT_MAX_UNAUTHENTICATED_PER_ADDRESS = 16
"""Unauthenticated sessions one source address may hold at once."""
NOFILE_FRACTION = 4
"""The default global cap is at most RLIMIT_NOFILE / this, leaving the rest of the
descriptors to authenticated sessions, listeners and files."""
LOG_INTERVAL_S = 10.0
"""At most one refusal (and one eviction) warning this often."""
IPV6_PREFIX = 64
"""IPv6 sources are counted by their /64: one host usually holds a whole /64."""


def descriptor_limit() -> int | None:
    """The process's soft RLIMIT_NOFILE, or None when unlimited."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return None if soft == resource.RLIM_INFINITY else soft


def default_max_unauthenticated() -> int:
    """``DEFAULT_MAX_UNAUTHENTICATED``, at most a quarter of the descriptor limit (min 1)."""
    limit = descriptor_limit()
    if limit is None:
        return DEFAULT_MAX_UNAUTHENTICATED
    return max(1, min(DEFAULT_MAX_UNAUTHENTICATED, limit // NOFILE_FRACTION))


def source_address(peername: object, sock: socket.socket | None = None) -> str:
    """The source that per-address limits count a peer by.

    IPv4: the address; IPv6: its /64 (an IPv4-mapped address counts as the IPv4 one);
    a Unix socket: the peer's uid (``uid N``, from SO_PEERCRED) where the kernel tells it.
    """
    if isinstance(peername, tuple) and peername and isinstance(peername[0], str):
        host = peername[0].split("%", 1)[0]
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            return host
        if isinstance(ip, ipaddress.IPv6Address):
            if ip.ipv4_mapped is not None:
                return str(ip.ipv4_mapped)
            return str(ipaddress.IPv6Network((ip, IPV6_PREFIX), strict=False))
        return str(ip)
    peercred = getattr(socket, "SO_PEERCRED", None)
    if sock is not None and peercred is not None and sock.family == socket.AF_UNIX:
        try:
            _pid, uid, _gid = struct.unpack("3i", sock.getsockopt(
                socket.SOL_SOCKET, peercred, struct.calcsize("3i")))
        except OSError:
            return "unix"
        return f"uid {uid}"
    return "unix"


class _Throttled:
    """One warning at most every ``interval`` seconds; the rest are counted and summed up."""

    def __init__(self, interval: float) -> None:
        self._interval = interval
        self._next = 0.0
        self._suppressed = 0

    def warn(self, message: str, *args: object) -> None:
        now = time.monotonic()
        if now < self._next:
            self._suppressed += 1
            return
        if self._suppressed:
            message += f" ({self._suppressed} more like it in the last {self._interval:g} s)"
            self._suppressed = 0
        self._next = now + self._interval
        logger.warning(message, *args)


class HandshakeLimiter:
    """Counts unauthenticated sessions per source and in all; refuses or evicts beyond caps.

    ``admit`` returns a ticket for a new session (or None: refused); ``release`` gives the
    ticket back once the session has authenticated or ended. An evicted session's ``evict``
    callback is called after its ticket is taken back, so a release from it is harmless.
    """

    def __init__(self, max_total: int, max_per_address: int, *, where: str = "") -> None:
        if max_total < 1 or max_per_address < 1:
            raise ValueError(f"max_unauthenticated {max_total} and "
                             f"max_unauthenticated_per_address {max_per_address} must be >= 1")
        self.max_total = max_total
        self.max_per_address = max_per_address
        self.where = where
        self.refused = 0
        """Peers refused for the per-address cap since start."""
        self.evicted = 0
        """Unauthenticated sessions dropped for the global cap since start."""
        self._tickets: OrderedDict[int, tuple[str, Callable[[], None]]] = OrderedDict()
        self._per_address: dict[str, int] = {}
        self._next_ticket = 0
        self._refusals = _Throttled(LOG_INTERVAL_S)
        self._evictions = _Throttled(LOG_INTERVAL_S)
        limit = descriptor_limit()
        if limit is not None and max_total > limit // 2:
            logger.warning("%smax_unauthenticated %d is more than half of the descriptor "
                           "limit (RLIMIT_NOFILE %d): idle unauthenticated sockets may stop "
                           "the server accepting", self._prefix(), max_total, limit)

    @property
    def unauthenticated(self) -> int:
        """Unauthenticated sessions now."""
        return len(self._tickets)

    def count(self, address: str) -> int:
        """Unauthenticated sessions of ``address`` now."""
        return self._per_address.get(address, 0)

    def admit(self, address: str, evict: Callable[[], None]) -> int | None:
        """A ticket for a new unauthenticated session from ``address``, or None (refused).

        At the global cap, the oldest session of the busiest source is evicted first."""
        held = self._per_address.get(address, 0)
        if held >= self.max_per_address:
            self.refused += 1
            self._refusals.warn(
                "%srefusing a connection from %s: it already holds %d unauthenticated "
                "sessions (max_unauthenticated_per_address %d)",
                self._prefix(), address, held, self.max_per_address)
            return None
        if len(self._tickets) >= self.max_total:
            self._evict_one(address)
        ticket = self._next_ticket
        self._next_ticket += 1
        self._tickets[ticket] = (address, evict)
        self._per_address[address] = held + 1
        return ticket

    def release(self, ticket: int | None) -> None:
        """The session of ``ticket`` authenticated or ended (idempotent)."""
        if ticket is None:
            return
        entry = self._tickets.pop(ticket, None)
        if entry is not None:
            self._uncount(entry[0])

    def _uncount(self, address: str) -> None:
        left = self._per_address[address] - 1
        if left:
            self._per_address[address] = left
        else:
            del self._per_address[address]

    def _evict_one(self, newcomer: str) -> None:
        busiest = max(self._per_address, key=self._per_address.__getitem__)
        victim = next(t for t, (a, _) in self._tickets.items() if a == busiest)
        address, evict = self._tickets.pop(victim)
        self._uncount(address)
        self.evicted += 1
        self._evictions.warn(
            "%sdropping the oldest unauthenticated session of %s for a new one from %s: "
            "%d unauthenticated sessions (max_unauthenticated %d)",
            self._prefix(), address, newcomer, self.max_total, self.max_total)
        try:
            evict()
        except Exception:  # pragma: no cover - an eviction must never stop an accept
            logger.exception("evicting an unauthenticated session of %s failed", address)

    def _prefix(self) -> str:
        return f"{self.where}: " if self.where else ""
