"""The shape of a policy graph: units, edges, root, commitment bounds, placement; validation.

``GraphSpec.validate`` refuses, naming the unit or edge: an unknown root, an edge to an unknown
unit, a unit unreachable from the root, ``k_min > k_max`` (or a bound below its floor), a cycle
without bounds (every unit on a cycle needs ``k_max`` and the graph a ``max_depth``), an unknown
fallback unit, a remote deadline without a fallback, and a placement other than device/desktop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

PLACEMENTS = ("device", "desktop")


@dataclass
class UnitSpec:
    """One unit: how to build it (``kind`` and ``options``), its edges, bounds and placement.

    ``k_min``/``k_max`` bound each invocation in environment actions emitted by the unit;
    ``deadline_ms`` is how long the engine waits for a remote unit before handing the step to
    ``fallback`` (a local unit).
    """

    name: str
    kind: str = "rule"
    edges: tuple[str, ...] = ()
    k_min: int = 1
    k_max: int | None = None
    placement: str = "device"
    deadline_ms: float | None = None
    fallback: str | None = None
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class GraphSpec:
    """Units by name (config order kept), the root and the maximum call-stack depth."""

    units: dict[str, UnitSpec]
    root: str
    max_depth: int | None = None

    def successors(self, name: str) -> tuple[str, ...]:
        """The units ``name`` may delegate to."""
        return self.units[name].edges

    def index(self, name: str) -> int:
        """Position of a unit in config order (its id on the wire)."""
        return list(self.units).index(name)

    def name_at(self, index: int) -> str:
        """The unit at position ``index``; ValueError if out of range."""
        names = list(self.units)
        if not 0 <= index < len(names):
            raise ValueError(f"unit index {index} is outside 0..{len(names) - 1}")
        return names[index]

    def validate(self) -> GraphSpec:
        """Raise ValueError naming the offending unit, edge or field; return self when valid."""
        units = self.units
        if not units:
            raise ValueError("graph has no units")
        if self.root not in units:
            raise ValueError(f"root={self.root!r} is not a unit (units: {', '.join(units)})")
        if self.max_depth is not None and self.max_depth < 1:
            raise ValueError(f"max_depth={self.max_depth} is below the limit 1")
        for spec in units.values():
            _check_unit(spec, units)
        reachable = self._reachable()
        for name in units:
            if name not in reachable:
                raise ValueError(f"unit {name!r} is unreachable from root {self.root!r}")
        cycle = _find_cycle(units)
        if cycle is not None:
            path = " -> ".join(cycle)
            if self.max_depth is None:
                raise ValueError(f"cycle {path} has no bound: max_depth is unset")
            for name in cycle[:-1]:
                if units[name].k_max is None:
                    raise ValueError(f"cycle {path} has no bound: unit {name!r} has k_max unset")
        return self

    def _reachable(self) -> set[str]:
        seen, todo = {self.root}, [self.root]
        while todo:
            for nxt in self.units[todo.pop()].edges:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        fallbacks = {u.fallback for u in self.units.values() if u.name in seen and u.fallback}
        return seen | fallbacks


def _check_unit(spec: UnitSpec, units: dict[str, UnitSpec]) -> None:
    name = spec.name
    for target in spec.edges:
        if target not in units:
            raise ValueError(f"edge {name!r} -> {target!r}: unknown unit {target!r}")
    if spec.k_min < 0:
        raise ValueError(f"unit {name!r}: k_min={spec.k_min} is below the limit 0")
    if spec.k_max is not None:
        if spec.k_max < 1:
            raise ValueError(f"unit {name!r}: k_max={spec.k_max} is below the limit 1")
        if spec.k_min > spec.k_max:
            raise ValueError(f"unit {name!r}: k_min={spec.k_min} exceeds k_max={spec.k_max}")
    if spec.placement not in PLACEMENTS:
        raise ValueError(f"unit {name!r}: placement={spec.placement!r} is not one of "
                         f"{', '.join(PLACEMENTS)}")
    if spec.fallback is not None:
        if spec.fallback not in units:
            raise ValueError(f"unit {name!r}: fallback={spec.fallback!r} is not a unit")
        if spec.fallback == name:
            raise ValueError(f"unit {name!r}: fallback={spec.fallback!r} is the unit itself")
    if spec.deadline_ms is not None:
        if spec.deadline_ms <= 0:
            raise ValueError(f"unit {name!r}: deadline_ms={spec.deadline_ms} is below the limit 0")
        if spec.fallback is None:
            raise ValueError(f"unit {name!r}: deadline_ms={spec.deadline_ms} needs a fallback")


def _find_cycle(units: dict[str, UnitSpec]) -> list[str] | None:
    """One directed cycle as a closed path [a, b, ..., a], or None."""
    white, grey, black = 0, 1, 2
    colour = dict.fromkeys(units, white)
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = grey
        stack.append(node)
        for nxt in units[node].edges:
            if colour[nxt] == grey:
                return stack[stack.index(nxt):] + [nxt]
            if colour[nxt] == white:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        colour[node] = black
        return None

    for start in units:
        if colour[start] == white:
            found = visit(start)
            if found:
                return found
    return None
