"""Call traces: JSON lines, one engine event a line; reading them back as call sequences.

Events: ``episode_start``, ``act``, ``call``, ``return``, ``forced_return``, ``fallback``,
``refused`` and ``episode_end``. Every event carries ``episode``, ``step`` (environment steps so
far in the episode), ``unit`` (the unit whose invocation it concerns), ``depth`` and ``reward``
(the episode's return so far).
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from device.bounded import DEFAULT_BACKUPS, DEFAULT_MAX_BYTES, RotatingWriter

EVENTS = ("episode_start", "act", "call", "return", "forced_return", "fallback", "refused",
          "episode_end")


class TraceWriter:
    """Collects events in memory and, given a path, writes them to a JSON-lines file.

    The file starts empty and rotates by size (`device.bounded.RotatingWriter`: PATH, PATH.1
    ... PATH.<backups>, ``max_bytes`` each), so a live trace of a service that runs for
    months stays bounded; ``max_bytes=None`` keeps one file of any size, for a finite run
    whose whole trace is read back (``graph run --trace``).
    """

    def __init__(self, path: str | Path | None = None, *, keep: bool = True,
                 max_bytes: int | None = DEFAULT_MAX_BYTES,
                 backups: int = DEFAULT_BACKUPS) -> None:
        self.events: list[dict[str, Any]] = []
        self._keep = keep
        self._file: IO[str] | RotatingWriter | None = None
        if path and max_bytes is not None:
            self._file = RotatingWriter(path, max_bytes, backups, mode="w", flush_each=False)
        elif path:
            self._file = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed by close())

    def emit(self, event: str, **fields: Any) -> None:
        """Record one event (``event`` must be one of EVENTS)."""
        if event not in EVENTS:
            raise ValueError(f"event={event!r} is not one of {', '.join(EVENTS)}")
        record = {"event": event, **{k: _jsonable(v) for k, v in fields.items()}}
        if self._keep:
            self.events.append(record)
        if self._file is not None:
            self._file.write(json.dumps(record, separators=(",", ":")) + "\n")

    def close(self) -> None:
        """Flush and close the file, if any."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_trace(path: str | Path) -> list[dict[str, Any]]:
    """Load a trace; ValueError naming the line for a line that is not an event object."""
    events = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{lineno}: not JSON ({exc.msg})") from None
            if not isinstance(record, dict) or record.get("event") not in EVENTS:
                raise ValueError(f"{path}:{lineno}: event={record!r:.60} is not a trace event")
            events.append(record)
    return events


@dataclass
class Invocation:
    """One call of a unit: steps [start, end), how it ended, and who actually acted."""

    unit: str
    depth: int
    start: int
    end: int | None = None
    ended: str = "open"
    actors: frozenset[str] = frozenset()


def invocations(events: list[dict[str, Any]]) -> dict[int, list[Invocation]]:
    """Rebuild every episode's invocations (in call order) from its events."""
    out: dict[int, list[Invocation]] = {}
    stacks: dict[int, list[Invocation]] = {}
    for ev in events:
        ep, kind = ev["episode"], ev["event"]
        calls = out.setdefault(ep, [])
        stack = stacks.setdefault(ep, [])
        if kind == "episode_start" or kind == "call":
            name = ev["unit"] if kind == "episode_start" else ev["to"]
            inv = Invocation(name, len(stack), ev["step"])
            calls.append(inv)
            stack.append(inv)
        elif kind in ("return", "forced_return") and stack:
            inv = stack.pop()
            inv.end, inv.ended = ev["step"], kind
        elif kind == "act" and stack:
            stack[-1].actors = stack[-1].actors | {ev.get("by", ev["unit"])}
        elif kind == "episode_end":
            while stack:
                inv = stack.pop()
                inv.end, inv.ended = ev["step"], "episode_end"
    return out


def format_trace(events: list[dict[str, Any]], *, max_calls: int = 40) -> str:
    """Readable call sequences, one block per episode, with per-unit counts."""
    lines = []
    ends = {ev["episode"]: ev for ev in events if ev["event"] == "episode_end"}
    fallbacks = Counter(ev["episode"] for ev in events if ev["event"] == "fallback")
    for ep, calls in invocations(events).items():
        end = ends.get(ep, {})
        lines.append(f"episode {ep}: return {end.get('reward', float('nan')):.2f}, "
                     f"{end.get('step', '?')} steps, {len(calls) - 1} calls, "
                     f"{fallbacks[ep]} fallbacks")
        for inv in calls[:max_calls]:
            span = f"{inv.start}-{inv.end if inv.end is not None else '?'}"
            note = {"forced_return": " forced", "episode_end": " (episode end)"}.get(inv.ended, "")
            others = sorted(inv.actors - {inv.unit})
            if others:
                note += f" [fallback: {', '.join(others)}]"
            lines.append(f"  {'  ' * inv.depth}{inv.unit} [{span}]{note}")
        if len(calls) > max_calls:
            lines.append(f"  ... {len(calls) - max_calls} more calls")
    per_unit = Counter(ev["to"] for ev in events if ev["event"] == "call")
    forced = sum(ev["event"] == "forced_return" for ev in events)
    returns = forced + sum(ev["event"] == "return" for ev in events)
    lines.append("calls per unit: " + (", ".join(f"{u}={n}" for u, n in per_unit.items())
                                       or "none"))
    lines.append(f"returns: {returns} ({forced} forced), fallbacks: {sum(fallbacks.values())}")
    return "\n".join(lines)


def timeline_figure(events: list[dict[str, Any]], *, title: str = "") -> Any:
    """The matplotlib figure `plot_timeline` saves: one row per unit, a bar where it acted, a
    red x where the graph fell back (on the row of the unit it fell back to), a dotted line
    where an episode starts; a legend below the axes says so whatever the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    acts = [ev for ev in events if ev["event"] == "act"]
    units = list(dict.fromkeys(ev.get("by", ev["unit"]) for ev in acts))
    row = {u: i for i, u in enumerate(units)}
    offset, last_ep, starts = 0, None, []
    spans: dict[str, list[tuple[int, int]]] = {u: [] for u in units}
    fallback_x = []
    for ev in events:
        if ev["event"] == "episode_start":
            if last_ep is not None:
                offset = max(offset, *(s + w for sp in spans.values() for s, w in sp[-1:]))
            last_ep = ev["episode"]
            starts.append(offset)
        elif ev["event"] == "act":
            x, who = offset + ev["step"], ev.get("by", ev["unit"])
            span = spans[who]
            if span and span[-1][0] + span[-1][1] == x:
                span[-1] = (span[-1][0], span[-1][1] + 1)
            else:
                span.append((x, 1))
        elif ev["event"] == "fallback":
            fallback_x.append((offset + ev["step"], ev["to"]))
    fig, ax = plt.subplots(figsize=(10, 1.6 + 0.5 * max(1, len(units))))
    for u, i in row.items():
        ax.broken_barh(spans[u], (i - 0.4, 0.8), color=f"C{i % 10}")
    for x, to in fallback_x:
        ax.plot([x], [row.get(to, 0)], "rx", markersize=6)
    for x in starts[1:]:
        ax.axvline(x, color="k", linewidth=0.5, linestyle=":")
    ax.set_yticks(range(len(units)), units)
    ax.set_ylabel("unit")
    ax.set_xlabel("environment step (episodes concatenated)")
    ax.set_title(title or "active unit per step")
    key = [Line2D([], [], color="C0", linewidth=6, label="the unit acted"),
           Line2D([], [], color="r", marker="x", linestyle="none",
                  label="fallback (on the row of the unit fallen back to)"),
           Line2D([], [], color="k", linewidth=0.5, linestyle=":", label="episode start")]
    fig.legend(handles=key, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    return fig


def plot_timeline(events: list[dict[str, Any]], out: str | Path, *, title: str = "") -> Path:
    """Draw which unit acted at every step (episodes side by side) to a PNG
    (`timeline_figure`)."""
    import matplotlib.pyplot as plt

    fig = timeline_figure(events, title=title)
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
