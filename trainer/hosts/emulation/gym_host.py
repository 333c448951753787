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
from device.hid.mapping import KEY_LEFT, KEY_RIGHT, KEY_UP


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


# MiniGrid's seven actions as key presses: turn left, turn right, forward, pick up, drop,
# toggle (open a door), done
MINIGRID_KEYS = (KEY_LEFT, KEY_RIGHT, KEY_UP, 0x13, 0x07, 0x17, 0x28)  # ←, →, ↑, P, D, T, Enter
MINIGRID_SCALE = 4  # the 84x84 view drawn at 336x336 on the host's screen


# the window the view is drawn in: a title bar and a border, as a desktop's window manager
# draws them (the device's crop check reads a window's frame, which does not change while the
# view does)
TITLE_BAR, BORDER = 24, 8
TITLE_COLOUR, BORDER_COLOUR = (38, 58, 92), (200, 200, 200)


class ViewScreen(gym.Wrapper):
    """A pixel environment whose screen is its own observation (MiniGrid's 84x84 view, what
    the pixel policy was trained on), drawn ``scale`` times larger, each pixel a square, in a
    window with a title bar and a border; `view_box` is where the view lies in the window."""

    def __init__(self, env: gym.Env, scale: int = MINIGRID_SCALE) -> None:
        super().__init__(env)
        self.scale = scale
        self._view: np.ndarray | None = None
        h, w = (int(n) * scale for n in env.observation_space.shape[:2])
        self.view_box = (BORDER, TITLE_BAR, w, h)  # x, y, width, height in the window
        self._window = np.empty((TITLE_BAR + h + BORDER, w + 2 * BORDER, 3), np.uint8)
        self._window[:] = BORDER_COLOUR
        self._window[:TITLE_BAR] = TITLE_COLOUR

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self._view = np.asarray(obs)
        return obs, info

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._view = np.asarray(obs)
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        if self._view is None:
            raise RuntimeError("render before reset")
        s, (x, y, w, h) = self.scale, self.view_box
        self._window[y:y + h, x:x + w] = np.repeat(np.repeat(self._view, s, axis=0), s, axis=1)
        return self._window.copy()


def minigrid_host(fifo: Path, task: str = "minigrid-doorkey", seed: int = 0,
                  **kwargs: Any) -> GymHost:
    """A MiniGrid task as the host: its screen the agent's 84x84 view (`MiniGridPixels`, one
    frame) at 4x in a framed window (`ViewScreen`), its input the seven `MINIGRID_KEYS`."""
    from trainer.library.pixel_envs import PIXEL_TASKS, make_pixel_env

    if not PIXEL_TASKS.get(task, "").startswith("MiniGrid"):
        raise ValueError(f"minigrid_host: task {task!r} is not a MiniGrid pixel task")
    env = ViewScreen(make_pixel_env(task, frame_stack=1))
    return GymHost(env, fifo, key_actions={k: i for i, k in enumerate(MINIGRID_KEYS)},
                   seed=seed, **kwargs)
