"""Live name lists of plug-in registries, for choice lists.

A registry is a plain ``dict`` keyed by name (``bridge.transports.TRANSPORTS``,
``device.actuate.SINKS``); :class:`Names` is the list of its names *as they are when asked*,
so a choice list built from it (argparse ``choices``, a config schema's
``Str(choices=...)``) takes in a plug-in registered after the list was made. In bridge/
because it is the lowest part every other part may import; stdlib only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence


class Names(Sequence[str]):
    """The names ``keys()`` returns now, in order; a read-only sequence of strings."""

    def __init__(self, keys: Callable[[], Iterable[str]]) -> None:
        self._keys = keys

    def _now(self) -> tuple[str, ...]:
        return tuple(self._keys())

    def __iter__(self) -> Iterator[str]:
        return iter(self._now())

    def __len__(self) -> int:
        return len(self._now())

    def __getitem__(self, index):  # type: ignore[override]
        return self._now()[index]

    def __contains__(self, name: object) -> bool:
        return name in self._now()

    def __repr__(self) -> str:
        return repr(self._now())

    def __str__(self) -> str:
        return ", ".join(self._now())
