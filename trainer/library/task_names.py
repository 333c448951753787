"""One set of task names for every command: the tables' short names and their Gymnasium ids.

The tasks live in two tables, each a short name -> Gymnasium id:
``trainer.library.pixel_envs.PIXEL_TASKS`` (`pinfactory train`) and
``trainer.lab.calf.calf_envs.ENV_SPECS`` (`pinfactory calf`). Wherever a task is named, any of these
is accepted, in any letter case:

- a short name of that command's table (``cartpole``, ``minigrid-doorkey``; ``doorkey`` for
  ``calf``);
- a Gymnasium id one of its tasks runs (``CartPole-v1``, ``MiniGrid-DoorKey-8x8-v0``);
- a short name of the other table for the same Gymnasium id (``doorkey`` for `train`,
  ``minigrid-doorkey`` for ``calf``).

`pixel_task` (here) and `trainer.lab.calf.calf_envs.calf_env` turn a name into their table's
short name, or raise ValueError in one line with the near names (difflib); `gym_id` turns a
short name into its Gymnasium id for the places that take any Gymnasium id (a graph.toml's
``[env] id``, `graph synth --env`). This module is in the library layer and knows only the
pixel table; the commands pass the CALF table (`calf_task_ids`) as ``others`` where a command
accepts its names, so no arrow runs up from the library to the lab.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping


def pixel_tasks() -> dict[str, str]:
    """`pinfactory train`'s tasks: short name -> Gymnasium id."""
    from trainer.library.pixel_envs import PIXEL_TASKS

    return dict(PIXEL_TASKS)


def _all_names(others: Mapping[str, str] | None = None) -> dict[str, str]:
    """Every short name of `pixel_tasks` and of `others` (another command's table, given by
    the layer that knows it) -> its Gymnasium id (the tables agree where they share a name)."""
    return {**(others or {}), **pixel_tasks()}


def resolve(name: str, table: Mapping[str, str], field: str,
            others: Mapping[str, str] | None = None) -> str:
    """The short name in ``table`` that ``name`` means (see the module docstring; `others`:
    another table whose short names are accepted for the same Gymnasium id); ValueError
    naming ``field``, the value and the near names otherwise."""
    if name in table:
        return name
    folded = str(name).casefold()
    for key in table:
        if key.casefold() == folded:
            return key
    ids = {env_id.casefold(): key for key, env_id in reversed(table.items())}
    if folded in ids:  # a Gymnasium id one of the table's tasks runs
        return ids[folded]
    other = {k.casefold(): v for k, v in _all_names(others).items()}
    if folded in other and other[folded].casefold() in ids:  # another table's short name
        return ids[other[folded].casefold()]
    raise ValueError(unknown_task(name, table, field))


def unknown_task(name: str, table: Mapping[str, str], field: str) -> str:
    """The one line for a task name ``table`` does not know: the nearest names first."""
    task_of = {env_id.casefold(): key for key, env_id in reversed(table.items())}
    candidates = {n.casefold(): n for n in (*table, *table.values())}
    near: dict[str, str] = {}  # task -> the nearest of its names, nearest task first
    for n in difflib.get_close_matches(str(name).casefold(), list(candidates), n=6, cutoff=0.6):
        near.setdefault(task_of.get(n, candidates[n]), candidates[n])
    hint = f"; did you mean {' or '.join(list(near.values())[:3])}?" if near else ""
    return (f"{field}={name!r} is not a known task{hint} (known: {', '.join(table)}, or "
            f"their Gymnasium ids: {', '.join(dict.fromkeys(table.values()))})")


def pixel_task(name: str, field: str = "--task", others: Mapping[str, str] | None = None
               ) -> str:
    """The `trainer.library.pixel_envs.PIXEL_TASKS` name that ``name`` means."""
    return resolve(name, pixel_tasks(), field, others)


def gym_id(name: str, others: Mapping[str, str] | None = None) -> str:
    """The Gymnasium id of a short task name of `pixel_tasks` or `others`; any other name
    unchanged (it is taken as a Gymnasium id, which gymnasium checks)."""
    folded = str(name).casefold()
    for key, env_id in _all_names(others).items():
        if key.casefold() == folded:
            return env_id
    return name
