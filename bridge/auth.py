"""Per-device keys and the HMAC challenge-response that authenticates a HELLO."""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import struct
import sys
import time
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from pathlib import Path

from .secure_files import read_private, write_private

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

NONCE_SIZE = 32
MIN_KEY_SIZE = 16
_VERSION = struct.Struct(">H")


def auth_response(key: bytes, nonce: bytes, device_id: str, version: int) -> bytes:
    """HMAC-SHA256(key, nonce || device_id (UTF-8) || version (u16, big-endian))."""
    message = nonce + device_id.encode() + _VERSION.pack(version)
    return hmac.new(key, message, hashlib.sha256).digest()


def generate_key() -> bytes:
    """A fresh random 32-byte device key."""
    return secrets.token_bytes(32)


class KeyStore(Mapping[str, bytes]):
    """Device id -> key, read from a JSON or TOML file with hex-encoded keys.

    Both formats hold one table ``devices``::

        {"devices": {"pi-01": "9f86d081..."}}        # keys.json
        [devices]                                     # keys.toml
        pi-01 = "9f86d081..."
    """

    def __init__(self, keys: Mapping[str, bytes]) -> None:
        for device_id, key in keys.items():
            if len(key) < MIN_KEY_SIZE:
                raise ValueError(
                    f"key for device {device_id!r} is {len(key)} bytes, "
                    f"shorter than minimum {MIN_KEY_SIZE}"
                )
        self._keys = dict(keys)

    @classmethod
    def load(cls, path: str | Path, *, insecure_permissions: bool = False) -> KeyStore:
        """Read a key file; the format follows the suffix (``.toml``, otherwise JSON).

        A file with any group or world bit is refused in one line (``chmod 600`` it) unless
        ``insecure_permissions`` (``--insecure-permissions``)."""
        path = Path(path)
        text = read_private(path, what="key store",
                            insecure_ok=insecure_permissions).decode()
        document = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        devices = document.get("devices") if isinstance(document, dict) else None
        if not isinstance(devices, dict):
            raise ValueError(f"{path}: no 'devices' table mapping device ids to hex keys")
        keys = {}
        for device_id, hex_key in devices.items():
            try:
                keys[device_id] = bytes.fromhex(hex_key)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: key for device {device_id!r} is not hex") from None
        return cls(keys)

    def save(self, path: str | Path, *, overwrite: bool = True) -> None:
        """Write the store in the format its suffix names (``.toml``, otherwise JSON), mode
        0600 from its creation; an existing file is replaced whole unless not ``overwrite``
        (then FileExistsError)."""
        path = Path(path)
        hex_keys = {device_id: key.hex() for device_id, key in self._keys.items()}
        if path.suffix == ".toml":
            # json.dumps quoting yields valid TOML basic strings for ids and hex keys.
            lines = [f"{json.dumps(d)} = {json.dumps(k)}" for d, k in hex_keys.items()]
            text = "[devices]\n" + "".join(line + "\n" for line in lines)
        else:
            text = json.dumps({"devices": hex_keys}, indent=2) + "\n"
        write_private(path, text, overwrite=overwrite)

    def __getitem__(self, device_id: str) -> bytes:
        return self._keys[device_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


class Authenticator:
    """Server side of the handshake: issues single-use nonces and verifies responses.

    A nonce is bound to the device id and version it was issued for, verifies at most
    once (it is removed whether or not the response matches) and expires after
    ``challenge_ttl`` seconds. At most ``max_pending`` challenges are outstanding, and at
    most ``max_pending_per_source`` for one source address: a source over its own cap loses
    its own oldest challenge, and a full table drops the oldest challenge of the source
    holding the most, so mass handshakes from one source never evict another's.
    """

    def __init__(
        self,
        keys: Mapping[str, bytes],
        *,
        challenge_ttl: float = 30.0,
        max_pending: int = 4096,
        max_pending_per_source: int = 16,
    ) -> None:
        if max_pending < 1 or max_pending_per_source < 1:
            raise ValueError(f"max_pending {max_pending} and max_pending_per_source "
                             f"{max_pending_per_source} must be >= 1")
        self._keys = keys
        self._challenge_ttl = challenge_ttl
        self._max_pending = max_pending
        self._max_per_source = max_pending_per_source
        # nonce -> (device id, version, deadline, source), oldest first
        self._pending: OrderedDict[bytes, tuple[str, int, float, str]] = OrderedDict()
        self._by_source: dict[str, OrderedDict[bytes, None]] = {}

    def challenge(self, device_id: str, version: int, source: str = "") -> bytes:
        """A fresh nonce for ``device_id`` asked from ``source`` (the peer's address);
        issued even for unknown ids, which then fail."""
        now = time.monotonic()
        self._expire(now)
        mine = self._by_source.setdefault(source, OrderedDict())
        if len(mine) >= self._max_per_source:
            self._drop(next(iter(mine)))
        if len(self._pending) >= self._max_pending:
            busiest = max(self._by_source, key=lambda s: len(self._by_source[s]))
            self._drop(next(iter(self._by_source[busiest])))
        nonce = secrets.token_bytes(NONCE_SIZE)
        self._pending[nonce] = (device_id, version, now + self._challenge_ttl, source)
        self._by_source.setdefault(source, OrderedDict())[nonce] = None
        return nonce

    def verify(self, nonce: bytes, device_id: str, version: int, response: bytes) -> bool:
        """Whether ``response`` answers ``nonce`` for this device; consumes the nonce."""
        issued = self._drop(nonce)
        if issued is None:
            return False
        issued_id, issued_version, deadline, _source = issued
        key = self._keys.get(device_id)
        if key is None or (issued_id, issued_version) != (device_id, version):
            return False
        expected = auth_response(key, nonce, device_id, version)
        return hmac.compare_digest(expected, response) and time.monotonic() <= deadline

    def discard(self, nonce: bytes) -> None:
        """Forget an unanswered nonce (its session ended before a valid response)."""
        self._drop(nonce)

    @property
    def pending(self) -> int:
        """Challenges issued and not yet answered."""
        return len(self._pending)

    def pending_from(self, source: str) -> int:
        """Challenges issued to ``source`` and not yet answered."""
        return len(self._by_source.get(source, ()))

    def _drop(self, nonce: bytes) -> tuple[str, int, float, str] | None:
        issued = self._pending.pop(nonce, None)
        if issued is not None:
            source = issued[3]
            mine = self._by_source[source]
            del mine[nonce]
            if not mine:
                del self._by_source[source]
        return issued

    def _expire(self, now: float) -> None:
        # Every challenge lives challenge_ttl, so the oldest are at the front.
        while self._pending:
            nonce, issued = next(iter(self._pending.items()))
            if issued[2] >= now:
                return
            self._drop(nonce)
