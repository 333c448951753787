"""Implementation forms of the encoder chosen by measurement, once per machine and shape.

Some of MiniConv's layers can be computed in more than one way with the same values (the first
conv one or two output columns per pass, `trainer.library.miniconv.wide_conv2d`); which is faster
depends on the CPU, the torch build, the thread count and the shapes. `choose` times each form
(forward+backward, medians of a few interleaved repeats, a budget well under a second) the
first time a key is seen and keeps the winner in a JSON file in the user's cache directory
(``$XDG_CACHE_HOME/pinfactory/encoder_tuning.json``, else ``~/.cache/pinfactory/``), keyed by
the CPU model, torch version, torch CPU capability, thread count and the shape. A different
torch (or CPU, or thread count) is a different key and is measured afresh. A file that cannot be
read or parsed is ignored with one warning line and written anew.

Torch is imported only to describe the machine, so config checks can import the choices.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.secure_files import write_private

log = logging.getLogger(__name__)

# The first conv's forms: output columns per pass. "auto" measures.
FIRST_CONV_FORMS = {"one": 1, "two": 2}
FIRST_CONV_CHOICES = ("auto", *FIRST_CONV_FORMS)

SCHEMA = 1
FILE_NAME = "encoder_tuning.json"
MAX_ENTRIES = 256  # the oldest measurements are dropped beyond this
BUDGET_S = 0.4  # measuring stops after this, once every form has MIN_REPEATS samples
MIN_REPEATS, MAX_REPEATS, WARMUP = 3, 5, 1
MARGIN = 0.02  # a later form must be this much faster than the first (the plain one) to win


def check_first_conv(value: object) -> str:
    """`value` if it is one of `FIRST_CONV_CHOICES`, else ValueError in one line."""
    if value not in FIRST_CONV_CHOICES:
        raise ValueError(f"first_conv = {value!r}: must be one of {', '.join(FIRST_CONV_CHOICES)}")
    return value  # type: ignore[return-value]


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/pinfactory`` (an absolute XDG_CACHE_HOME only), else
    ``~/.cache/pinfactory``."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "pinfactory"


def cpu_model() -> str:
    """The "model name" of /proc/cpuinfo (else what `platform` knows)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"


def machine_key() -> dict[str, Any]:
    """What a measurement holds for: CPU model, torch version and CPU capability, threads."""
    import torch

    return {"cpu": cpu_model(), "torch": torch.__version__,
            "capability": torch.backends.cpu.get_cpu_capability(),
            "threads": torch.get_num_threads()}


def key_string(key: Mapping[str, Any]) -> str:
    return json.dumps(key, sort_keys=True, separators=(",", ":"))


def measure_medians(variants: Mapping[str, Callable[[], object]], *, budget_s: float = BUDGET_S,
                    clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Median seconds of each variant: `WARMUP` untimed calls each, then rounds that call every
    variant once (in alternating order, so drift hits them alike), `MIN_REPEATS` rounds at
    least, more up to `MAX_REPEATS` while the whole (warmup included) is under `budget_s`."""
    start = clock()
    for fn in variants.values():
        for _ in range(WARMUP):
            fn()
    samples: dict[str, list[float]] = {k: [] for k in variants}
    names = list(variants)
    for r in range(MAX_REPEATS):
        if r >= MIN_REPEATS and clock() - start > budget_s:
            break
        for name in names if r % 2 == 0 else reversed(names):
            t0 = clock()
            variants[name]()
            samples[name].append(clock() - t0)
    return {k: statistics.median(v) for k, v in samples.items()}


def pick(seconds: Mapping[str, float], margin: float = MARGIN) -> str:
    """The fastest form; the first listed unless another beats it by more than `margin`."""
    names = list(seconds)
    best = min(names, key=lambda k: seconds[k])
    return best if seconds[best] < seconds[names[0]] * (1 - margin) else names[0]


@dataclass(frozen=True)
class Choice:
    """A form chosen for one key: by measurement now, from the cache file, or forced."""

    name: str
    seconds: dict[str, float] = field(default_factory=dict)  # median per form, where measured
    source: str = "measured"  # measured | cache | forced
    key: dict[str, Any] = field(default_factory=dict)


class TuningCache:
    """The measurements file (see the module doc), read once, with an in-process memo."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or cache_dir() / FILE_NAME
        self._entries: dict[str, dict[str, Any]] | None = None

    def entries(self) -> dict[str, dict[str, Any]]:
        if self._entries is None:
            self._entries = self._read()
        return self._entries

    def _read(self) -> dict[str, dict[str, Any]]:
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {}
        except (OSError, UnicodeDecodeError) as exc:
            return self._ignored(f"unreadable ({exc.__class__.__name__}: {exc})")
        try:
            raw = json.loads(text)
        except ValueError as exc:
            return self._ignored(f"not JSON ({exc})")
        entries = raw.get("entries") if isinstance(raw, dict) else None
        if not isinstance(raw, dict) or raw.get("schema") != SCHEMA or not isinstance(entries,
                                                                                      dict):
            return self._ignored(f"not a schema {SCHEMA} tuning file")
        if not all(isinstance(v, dict) and isinstance(v.get("choice"), str)
                   for v in entries.values()):
            return self._ignored("an entry without a choice")
        return entries

    def _ignored(self, why: str) -> dict[str, dict[str, Any]]:
        log.warning("encoder tuning cache %s: %s; ignored, it will be rewritten", self.path, why)
        return {}

    def get(self, key: Mapping[str, Any]) -> dict[str, Any] | None:
        return self.entries().get(key_string(key))

    def put(self, key: Mapping[str, Any], entry: dict[str, Any]) -> None:
        """Record `entry` for `key` and write the file (0600, atomically, in a 0700 folder);
        a failed write is one warning line (the choice still holds in this process)."""
        entries = self.entries()
        entries[key_string(key)] = entry
        while len(entries) > MAX_ENTRIES:
            del entries[min(entries, key=lambda k: entries[k].get("measured_at", 0))]
        text = json.dumps({"schema": SCHEMA, "entries": entries}, indent=1, sort_keys=True) + "\n"
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            write_private(self.path, text, overwrite=True)
        except OSError as exc:
            log.warning("encoder tuning cache %s: not written (%s)", self.path, exc)


_CACHES: dict[Path, TuningCache] = {}


def default_cache() -> TuningCache:
    """The process's cache object for the current cache directory."""
    path = cache_dir() / FILE_NAME
    if path not in _CACHES:
        _CACHES[path] = TuningCache(path)
    return _CACHES[path]


def choose(shape: Mapping[str, Any], variants: Mapping[str, Callable[[], object]], *,
           cache: TuningCache | None = None, machine: Mapping[str, Any] | None = None,
           measure: Callable[..., Mapping[str, float]] = measure_medians) -> Choice:
    """The form of `variants` (name -> one forward+backward at `shape`; the first is the plain
    form, kept on a tie) for this machine: the cached one, else measured and cached."""
    names = list(variants)
    if len(names) == 1:
        return Choice(names[0], source="forced")
    cache = cache or default_cache()
    key = {**(machine or machine_key()), "shape": dict(shape)}
    entry = cache.get(key)
    if entry is not None and entry["choice"] in variants:
        return Choice(entry["choice"], dict(entry.get("seconds") or {}), "cache", key)
    if entry is not None:
        log.warning("encoder tuning cache %s: choice %r is not one of %s; measuring again",
                    cache.path, entry["choice"], ", ".join(names))
    seconds = {k: float(v) for k, v in measure(variants).items()}
    name = pick(seconds)
    cache.put(key, {"choice": name, "seconds": seconds, "measured_at": time.time()})
    log.debug("encoder tuning: %s for %s (%s)", name, key_string(shape),
             ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in seconds.items()))
    return Choice(name, seconds, "measured", key)
