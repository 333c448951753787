"""Structures whose size is fixed when they are made, for a process that runs for months.

- :class:`RingBuffer`: the last ``capacity`` float samples (a preallocated float64 array, so its
  memory is ``8 * capacity`` bytes from the first sample to the billionth). Its percentiles and
  median are *exact over the window* it holds: the last ``capacity`` samples, not the whole run.
  There is no approximation error; the only bound is the window (``DEFAULT_CAPACITY`` = 4096
  samples, about 2 minutes of decisions at 30 per second).
- :class:`RotatingWriter`: a text file that rotates by size with a kept count, with the
  semantics of :class:`logging.handlers.RotatingFileHandler`: ``FILE`` is written; when a write
  would take it past ``max_bytes`` it becomes ``FILE.1`` (``FILE.1`` becomes ``FILE.2`` ... and
  ``FILE.N`` is dropped), so the files together never exceed ``(backups + 1) * max_bytes`` plus
  one record.
- :class:`RateLimit`: lets a repeated log line through at most once per interval and counts
  what it held back, so a flapping link cannot fill a card with the same sentence.

The device and the trainer both import these (``device`` never imports ``trainer``).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

DEFAULT_CAPACITY = 4096
"""Samples a :class:`RingBuffer` keeps unless told otherwise."""
DEFAULT_MAX_BYTES = 10 * 1024 * 1024
"""Size at which a :class:`RotatingWriter` file rotates (10 MiB)."""
DEFAULT_BACKUPS = 3
"""Rotated files a :class:`RotatingWriter` keeps (``FILE.1`` ... ``FILE.3``)."""


class RingBuffer:
    """The last ``capacity`` float samples, in a fixed-size array.

    ``count`` is every sample ever appended; ``len()`` the number held now (at most
    ``capacity``). Percentiles are numpy's (linear interpolation) over the held samples.
    """

    __slots__ = ("_data", "_next", "count")

    def __init__(self, capacity: int = DEFAULT_CAPACITY, values: Iterable[float] = ()) -> None:
        if capacity < 1:
            raise ValueError(f"ring buffer capacity = {capacity}: must be >= 1")
        self._data = np.empty(capacity, dtype=np.float64)
        self._next = 0
        self.count = 0
        self.extend(values)

    @property
    def capacity(self) -> int:
        """The most samples it holds."""
        return len(self._data)

    @property
    def nbytes(self) -> int:
        """Bytes of sample storage: fixed at ``8 * capacity``."""
        return self._data.nbytes

    def append(self, value: float) -> None:
        """Add one sample, overwriting the oldest once full."""
        self._data[self._next] = value
        self._next = (self._next + 1) % len(self._data)
        self.count += 1

    def extend(self, values: Iterable[float]) -> None:
        """Append each of ``values`` in order."""
        for v in values:
            self.append(v)

    def __len__(self) -> int:
        return min(self.count, len(self._data))

    def __bool__(self) -> bool:
        return self.count > 0

    def last(self, n: int) -> np.ndarray:
        """The latest ``min(n, len(self))`` samples, oldest first (a copy)."""
        n = max(0, min(n, len(self)))
        if n == 0:
            return np.empty(0, dtype=np.float64)
        start = (self._next - n) % len(self._data)
        if start + n <= len(self._data):
            return self._data[start:start + n].copy()
        return np.concatenate((self._data[start:], self._data[:self._next]))

    def values(self) -> np.ndarray:
        """Every held sample, oldest first (a copy)."""
        return self.last(len(self))

    def __iter__(self) -> Iterator[float]:
        return iter(self.values().tolist())

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0..100) of the held samples; None when empty."""
        return float(np.percentile(self.values(), q)) if self else None

    def median(self) -> float | None:
        """The median of the held samples; None when empty."""
        return self.percentile(50)

    def quantiles(self) -> dict[str, float | None]:
        """``{"p50", "p95", "p99"}`` of the held samples (Nones when empty)."""
        if not self:
            return {"p50": None, "p95": None, "p99": None}
        p50, p95, p99 = np.percentile(self.values(), (50, 95, 99))
        return {"p50": float(p50), "p95": float(p95), "p99": float(p99)}

    def __repr__(self) -> str:
        return f"RingBuffer(capacity={self.capacity}, held={len(self)}, count={self.count})"


def as_ring(values: RingBuffer | Iterable[float], capacity: int = DEFAULT_CAPACITY) -> RingBuffer:
    """``values`` itself if it is a ring buffer, else a new one holding (the last of) them."""
    return values if isinstance(values, RingBuffer) else RingBuffer(capacity, values)


class RotatingWriter:
    """A text file that rotates by size: ``path``, ``path.1`` ... ``path.<backups>``.

    Each :meth:`write` is one record (a line); a record that would take ``path`` past
    ``max_bytes`` first rotates it, so a record is never split across files. ``mode="w"``
    starts ``path`` empty (older rotated files are left alone), ``"a"`` appends. Writes are
    flushed when ``flush_each`` (the default), so a reader tailing ``path`` sees whole lines.
    """

    def __init__(self, path: str | Path, max_bytes: int = DEFAULT_MAX_BYTES,
                 backups: int = DEFAULT_BACKUPS, *, mode: str = "a",
                 flush_each: bool = True) -> None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes = {max_bytes}: must be >= 1")
        if backups < 0:
            raise ValueError(f"backups = {backups}: must be >= 0")
        if mode not in ("a", "w"):
            raise ValueError(f"mode = {mode!r}: must be 'a' or 'w'")
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.backups = backups
        self.flush_each = flush_each
        self.rotations = 0
        self._file = open(self.path, mode, encoding="utf-8")  # noqa: SIM115 (closed by close())
        self._size = self.path.stat().st_size if mode == "a" else 0

    @property
    def closed(self) -> bool:
        return self._file.closed

    def files(self) -> list[Path]:
        """The files it has now, newest first."""
        names = [self.path] + [self.path.with_name(f"{self.path.name}.{i}")
                               for i in range(1, self.backups + 1)]
        return [p for p in names if p.exists()]

    def write(self, text: str) -> int:
        """Write one record (rotating first if it would not fit); returns characters written."""
        size = len(text.encode("utf-8"))
        if self._size > 0 and self._size + size > self.max_bytes:
            self._rotate()
        n = self._file.write(text)
        self._size += size
        if self.flush_each:
            self._file.flush()
        return n

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> RotatingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _rotate(self) -> None:
        self._file.close()
        if self.backups == 0:
            self._file = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        else:
            for i in range(self.backups - 1, 0, -1):
                src = self.path.with_name(f"{self.path.name}.{i}")
                if src.exists():
                    os.replace(src, self.path.with_name(f"{self.path.name}.{i + 1}"))
            os.replace(self.path, self.path.with_name(f"{self.path.name}.1"))
            self._file = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        self._size = 0
        self.rotations += 1


class RateLimit:
    """At most one pass per ``interval_s`` per key; counts the calls it refused.

    ``allow(key)`` returns None when the line should be held back, else the number of lines
    held back since the last pass (0 the first time), for a "(N more like it)" suffix.
    """

    def __init__(self, interval_s: float = 60.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def allow(self, key: str) -> int | None:
        now = self._clock()
        last = self._last.get(key, -math.inf)
        if now - last < self.interval_s:
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._held.pop(key, 0)

    def reset(self, key: str) -> None:
        """Forget ``key`` (the condition ended: its next occurrence is news again)."""
        self._last.pop(key, None)
        self._held.pop(key, None)
