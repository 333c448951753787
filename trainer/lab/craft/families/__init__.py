"""The procedural families (thesis §6.3, generator (a)): each a parameter space sampled
reproducibly from a numpy Generator, its environments behind the fixed interface of
`trainer.lab.craft.interface`, and a privileged agent that reads their state.

- ``tetris``: tetris-gymnasium's engine with varied boards, pieces, gravity, rules, rewards;
- ``catcher``: a paddle catching good falling objects and dodging bad ones;
- ``maze``: a maze to clear of coins while enemies roam it.
"""

from __future__ import annotations

from trainer.lab.craft.families.catcher import CatcherFamily
from trainer.lab.craft.families.maze import MazeFamily
from trainer.lab.craft.families.tetris import TetrisFamily
from trainer.lab.craft.interface import Family

#: family name -> `Family`
FAMILIES: dict[str, Family] = {f.name: f for f in (TetrisFamily(), CatcherFamily(),
                                                   MazeFamily())}


def get_family(name: str) -> Family:
    """The family called ``name``; one ValueError line listing the families otherwise."""
    if name not in FAMILIES:
        raise ValueError(f"family = {name!r}: must be one of {', '.join(FAMILIES)}")
    return FAMILIES[name]


__all__ = ["FAMILIES", "CatcherFamily", "MazeFamily", "TetrisFamily", "get_family"]
