"""The tasks an emulated host plays through the split loop, and what each needs: its window,
its keys, its longest episode, what counts as an episode played, and where the task's picture
lies in the window when the device's bundle must crop it there.

`pinfactory eval --split` and `bench/robustness.py` play through these, so a task added here is
one both take.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trainer.hosts.emulation.gym_host import (
    BORDER,
    MINIGRID_KEYS,
    MINIGRID_SCALE,
    TITLE_BAR,
    GymHost,
    cartpole_host,
    minigrid_host,
)

CARTPOLE_WINDOW = (600, 400)  # gymnasium's CartPole render, width x height


@dataclass(frozen=True)
class HostKind:
    """One task as an emulated host (see the module)."""

    task: str
    window: tuple[int, int]  # width, height of what the host draws
    max_steps: int
    plays: float  # an episode with at least this return is played (CartPole: 475 of 500)
    plays_label: str
    # where the task's picture lies in the window (x, y, width, height), when the bundle must
    # crop it there (MiniGrid's view inside its window frame); None: the run's own preprocess
    view: tuple[int, int, int, int] | None = None
    # a host that waits for each key (MiniGrid): a frame the device misses changes nothing,
    # and a device for it skips repeated frames (`[control] skip_repeats_ms`); False: the task
    # moves on by itself (CartPole: a missed frame is a step with the key held)
    turn_based: bool = False

    def preprocess(self) -> Any:
        """The bundle's preprocess for this window (None: the one the run recorded)."""
        from shaders.preprocess import CropWindow, Preprocess

        if self.view is None:
            return None
        return Preprocess("nearest", CropWindow(*self.view), (self.window[1], self.window[0]))

    def host(self, fifo: Path, seed: int, reseed: bool = False) -> GymHost:
        """The host, its first episode on ``seed`` (with ``reseed``, episode i on seed + i)."""
        if self.task == "cartpole":
            return cartpole_host(fifo, seed=seed, reseed=reseed)
        return minigrid_host(fifo, self.task, seed=seed, reseed=reseed)

    def mapping(self) -> Any:
        """The device's action-to-key mapping for this host."""
        from device.hid.mapping import DiscreteKeyMapping

        return DiscreteKeyMapping() if self.task == "cartpole" else \
            DiscreteKeyMapping(keys=MINIGRID_KEYS)


def _minigrid(task: str, max_steps: int) -> HostKind:
    """MiniGrid's 84x84 view at 4x in its framed window (`gym_host.ViewScreen`); its return is
    1 - 0.9 * steps / max_steps on success, 0 on failure."""
    side = 84 * MINIGRID_SCALE
    return HostKind(task, (side + 2 * BORDER, TITLE_BAR + side + BORDER), max_steps, 1e-9,
                    "success", (BORDER, TITLE_BAR, side, side), turn_based=True)


HOST_KINDS: dict[str, HostKind] = {
    "cartpole": HostKind("cartpole", CARTPOLE_WINDOW, 500, 475.0, "episodes >= 475"),
    "minigrid-doorkey": _minigrid("minigrid-doorkey", 640),
    "minigrid-empty": _minigrid("minigrid-empty", 256),
}


def host_kind(task: str, what: str) -> HostKind:
    """The `HostKind` of ``task``; ValueError in one line, starting with ``what``, for a task
    no emulated host plays."""
    try:
        return HOST_KINDS[task]
    except KeyError:
        raise ValueError(f"{what}: {task} has no emulated host to play it through the split "
                         f"loop (only {', '.join(HOST_KINDS)})") from None


__all__ = ["HOST_KINDS", "HostKind", "host_kind"]
