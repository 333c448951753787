"""MiniGrid's privileged teacher for ``pinfactory train --teacher state``.

MiniGrid's true state is its full grid: every cell's object, colour and state, the agent's
position and direction, and what the agent carries. The teacher is the omniscient planner of
`trainer.lab.synthesis.expert` (breadth-first search on that grid): it needs no training, solves
the tasks it knows every episode, and keeps no memory between steps, so it labels any state a
DAgger rollout reaches, whoever acted before.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def minigrid_state(env: Any) -> np.ndarray:
    """The full grid as MiniGrid's fully observable encoding, (width, height, 3) object,
    colour and state indices with the agent in its cell (its direction as the state), then
    what it carries (object and colour index, 0 0 for nothing); flattened, float32."""
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX

    grid = env.grid.encode()
    x, y = env.agent_pos
    grid[x, y] = (OBJECT_TO_IDX["agent"], COLOR_TO_IDX["red"], env.agent_dir)
    held = env.carrying
    carrying = (OBJECT_TO_IDX[held.type], COLOR_TO_IDX[held.color]) if held else (0, 0)
    return np.concatenate([grid.ravel(), carrying]).astype(np.float32)


class GridPlannerTeacher:
    """The omniscient planner as a teacher: one action per environment from its true grid."""

    kind = "minigrid-planner"  # the "type" of its teacher.json

    def act_in(self, envs: list[Any]) -> np.ndarray:
        """The planner's action in each environment's current state (int64)."""
        from trainer.lab.synthesis.expert import Expert

        actions = []
        for env in envs:
            expert = Expert(env, "omniscient")
            expert.reset(None)  # omniscient: every cell known, no observation read
            actions.append(expert.act())
        return np.asarray(actions, dtype=np.int64)

    def save(self, path: str | Path) -> None:
        """What the teacher was, as JSON (it has no weights)."""
        Path(path).write_text(json.dumps({"type": self.kind, "view": "omniscient"}) + "\n")

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> GridPlannerTeacher:
        """The teacher a teacher.json holds (its parsed contents)."""
        return cls()

