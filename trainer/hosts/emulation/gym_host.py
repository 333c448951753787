"""A Gymnasium environment as the host computer: its render is the screen the device captures,
and the HID reports the device's gadget writes are its only input."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.host import EmulatedHost
from device.hid.mapping import KEY_LEFT, KEY_RIGHT


@dataclass
class GymHost:
    """Steps `env` once per key press it receives; `key_actions` maps HID key codes to actions.

    The host reads the gadget's FIFO (`endpoint`), exactly the bytes a real host's HID driver
    would get, and never sees the device's actions directly. The first episode starts on
    environment seed `seed`; with `reseed`, episode ``i`` on ``seed + i`` (as `pinfactory eval`
    seeds its episodes), else the environment's own generator goes on.
    """

    env: gym.Env
    fifo: Path
    key_actions: dict[int, int] = field(default_factory=lambda: {KEY_LEFT: 0, KEY_RIGHT: 1})
    seed: int = 0
    returns: list[float] = field(default_factory=list)
    reseed: bool = False
    steps: int = 0

    def __post_init__(self) -> None:
        from device.hid.descriptors import KEYBOARD

        self.hid = self._new_hid()
        self.endpoint = EmulatedGadgetEndpoint(self.fifo, KEYBOARD, self.hid)
        self.env.reset(seed=self.seed)
        self._episode_return = 0.0

    def _new_hid(self) -> EmulatedHost:
        """The host-side HID state the endpoint feeds (a subclass may keep more of it)."""
        return EmulatedHost()

    def render(self) -> np.ndarray:
        return np.asarray(self.env.render())

    def step(self, action: Any) -> None:
        """One env step with ``action``, keeping the returns; resets at an episode's end."""
        _, reward, terminated, truncated, _ = self.env.step(action)
        self._episode_return += float(reward)
        self.steps += 1
        if terminated or truncated:
            self.returns.append(self._episode_return)
            self._episode_return = 0.0
            self.env.reset(seed=self.seed + len(self.returns) if self.reseed else None)

    def pump(self) -> int:
        """Read the reports waiting in the gadget FIFO and apply each key press; returns steps."""
        self.endpoint.poll()
        stepped = 0
        # Take what arrived and trim it from the host, so its event list stays as short as one
        # poll's worth over a run of any length.
        events = self.hid.events[:]
        del self.hid.events[:len(events)]
        for event in events:
            if event.kind != "key_down" or event.code not in self.key_actions:
                continue
            self.step(self.key_actions[event.code])
            stepped += 1
        return stepped

    def close(self) -> None:
        self.endpoint.close()
        self.env.close()


def cartpole_host(fifo: Path, seed: int = 0, **kwargs: Any) -> GymHost:
    return GymHost(gym.make("CartPole-v1", render_mode="rgb_array"), fifo, seed=seed, **kwargs)
