"""Pixel tasks: classic-control and MiniGrid environments seen as 84x84 RGB frames, 3 deep.

Frames are resized with `shaders.preprocess`, the same function the device's preprocess pass
computes, so a policy trains on exactly the input the device will give it. The filter and crop
window are a `shaders.preprocess.Preprocess` (nearest, whole frame by default); `TASK_CROPS`
holds each task's window, and `task_preprocess` builds one for a task.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from device.capture.conditions import apply_luts
from shaders.preprocess import (
    CropWindow,
    Preprocess,
    area_resize,
    check_filter,
    preprocess_frame,
    source_indices,
)

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo reads it on import: headless by default

FRAME_SIZE = 84
FRAME_STACK = 3
#: Frames between two draws of a `PixelObservation`'s capture colour within an episode.
COLOUR_EVERY = 64

ColourDraw = Callable[[], "np.ndarray | None"]
"""Draws a capture chain's colour: (3, 256) uint8 tables, or None for the nominal colour."""


class ColourSchedule:
    """When an environment's capture colour is drawn: at its first frame after every reset,
    and every COLOUR_EVERY frames after that (a chain's colour lasts, but not forever)."""

    def __init__(self, draw: ColourDraw | None) -> None:
        self.draw = draw
        self.luts: np.ndarray | None = None
        self._since_draw = 0

    def reset(self) -> None:
        self._since_draw = COLOUR_EVERY  # a fresh colour for the new episode's first frame

    def next_frame(self) -> np.ndarray | None:
        """The tables for the next frame (None: nominal colour)."""
        if self.draw is not None:
            if self._since_draw >= COLOUR_EVERY:
                self.luts, self._since_draw = self.draw(), 0
            self._since_draw += 1
        return self.luts


class PixelObservation(gym.ObservationWrapper):
    """Replace the observation by the rendered frame preprocessed to (size, size, 3) uint8.

    CartPole (the pixel task trained most) is drawn by `CartPoleFrames`: the same pixels as
    ``render()`` then `preprocess_frame`, at about a sixth of the cost. ``direct=False``
    always takes the general path. `preprocess` is the filter and crop (nearest, whole frame
    by default).

    `colour` emulates the colour of a capture chain (`device.capture.conditions`: gamma,
    gain, quantisation range): its tables are drawn at every reset and every COLOUR_EVERY
    frames and applied to the rendered picture *before* the resize, where a real chain
    applies them (after an area filter a curve or a clipping gain is not the same map).
    """

    def __init__(self, env: gym.Env, size: int = FRAME_SIZE, direct: bool = True,
                 preprocess: Preprocess | None = None, colour: ColourDraw | None = None) -> None:
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(f"render_mode = {env.render_mode!r}: PixelObservation needs "
                             "'rgb_array'")
        self.size = size
        self.preprocess = preprocess or Preprocess()
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.frames = CartPoleFrames(env.unwrapped, size, self.preprocess) if direct \
            and CartPoleFrames.handles(env.unwrapped) else None
        self.colour = ColourSchedule(colour)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        self.colour.reset()
        return super().reset(**kwargs)

    def observation(self, observation: Any) -> np.ndarray:
        luts = self.colour.next_frame()
        if self.frames is not None:
            return self.frames.frame(luts)
        frame = np.asarray(self.env.render())
        if luts is not None:
            frame = apply_luts(frame, luts)
        window = self.preprocess.window(*frame.shape[:2])
        return preprocess_frame(frame, self.size, self.size, window,
                                self.preprocess.filter)[..., :3]


class CartPoleFrames:
    """CartPole's picture, drawn as gymnasium's ``CartPoleEnv.render`` draws it, resized.

    It draws on one reused surface and reads, straight from it, only the pixels the resize
    keeps (flipping rows as render's vertical flip does), instead of allocating, flipping and
    copying the whole 600x400 frame; the area filter reads the crop window through a flipped
    view. Tests check it against ``render()`` pixel for pixel.
    """

    POLE_COLOUR = (202, 152, 101)
    AXLE_COLOUR = (129, 132, 203)

    def __init__(self, env: gym.Env, size: int, preprocess: Preprocess | None = None) -> None:
        import pygame

        self.env = env
        self.size = size
        width, height = env.screen_width, env.screen_height
        self.surface = pygame.Surface((width, height))
        pre = preprocess or Preprocess()
        self.area = pre.filter == "area"
        self.window = w = pre.window(height, width)
        rows = height - 1 - source_indices(w.height, w.y, size)  # render() flips vertically
        self.index = (source_indices(w.width, w.x, size)[None, :], rows[:, None])

    @staticmethod
    def handles(env: gym.Env) -> bool:
        from gymnasium.envs.classic_control.cartpole import CartPoleEnv

        return type(env) is CartPoleEnv

    def frame(self, luts: np.ndarray | None = None) -> np.ndarray:
        """The current state's (size, size, 3) uint8 frame; with `luts` ((3, 256) uint8)
        the picture's colours mapped through them before the resize."""
        import pygame
        from pygame import gfxdraw

        env, surf = self.env, self.surface
        width = env.screen_width
        scale = width / (env.x_threshold * 2)
        pole_width, pole_length = 10.0, scale * (2 * env.length)
        cart_width, cart_height = 50.0, 30.0
        x = env.state
        surf.fill((255, 255, 255))
        cart_x, cart_y = x[0] * scale + width / 2.0, 100
        axle_offset = cart_height / 4.0
        cart = [(cx + cart_x, cy + cart_y)
                for cx, cy in _corners(cart_width / 2, cart_height / 2, -cart_height / 2)]
        gfxdraw.aapolygon(surf, cart, (0, 0, 0))
        gfxdraw.filled_polygon(surf, cart, (0, 0, 0))
        pole = []
        for corner in _corners(pole_width / 2, pole_length - pole_width / 2, -pole_width / 2):
            v = pygame.math.Vector2(corner).rotate_rad(-x[2])
            pole.append((v[0] + cart_x, v[1] + cart_y + axle_offset))
        gfxdraw.aapolygon(surf, pole, self.POLE_COLOUR)
        gfxdraw.filled_polygon(surf, pole, self.POLE_COLOUR)
        axle = (int(cart_x), int(cart_y + axle_offset), int(pole_width / 2))
        gfxdraw.aacircle(surf, *axle, self.AXLE_COLOUR)
        gfxdraw.filled_circle(surf, *axle, self.AXLE_COLOUR)
        gfxdraw.hline(surf, 0, width, cart_y, (0, 0, 0))
        view = pygame.surfarray.pixels3d(surf)  # (width, height, 3), no copy
        if self.area:
            w = self.window
            image = view.transpose(1, 0, 2)[::-1]  # render()'s picture, still no copy
            band = image[w.y:w.y + w.height, w.x:w.x + w.width]
            if luts is not None:
                band = apply_luts(band, luts)
            pixels = area_resize(band, self.size, self.size)
            del image, band
        else:
            pixels = view[self.index]
            if luts is not None:  # a pointwise map commutes with picking pixels
                pixels = apply_luts(pixels, luts)
        del view  # unlocks the surface
        return pixels


def _corners(half_width: float, top: float, bottom: float) -> list[tuple[float, float]]:
    """A rectangle's corners in the order CartPole's render lists them."""
    return [(-half_width, bottom), (-half_width, top), (half_width, top), (half_width, bottom)]


class FrameBuffer:
    """The last ``length`` observations, oldest first; after `reset`, ``length`` copies of the
    first. ``flat`` (the default): each kept as a flat float32 copy, with the stack's bounds
    in ``low``/``high`` (the CALF state augmentation, `trainer.lab.calf.augment.Augmenter`);
    otherwise kept as they come (image frames, `FrameStack`)."""

    def __init__(self, obs_space: gym.spaces.Space, length: int, flat: bool = True) -> None:
        if length < 1:
            raise ValueError(f"frame_stack={length!r} is outside the allowed range [1, inf)")
        if not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"state augmentation needs a Box observation space, got {obs_space}")
        self._k = length
        self._flat = flat
        self.low = np.tile(obs_space.low.ravel().astype(np.float32), length)
        self.high = np.tile(obs_space.high.ravel().astype(np.float32), length)
        self._frames: deque[np.ndarray] = deque(maxlen=length)

    def _keep(self, obs: Any) -> np.ndarray:
        return np.array(obs, dtype=np.float32).ravel() if self._flat else obs

    def reset(self, obs: Any) -> None:
        self._frames.extend([self._keep(obs)] * self._k)

    def receive(self, obs: Any) -> None:
        self._frames.append(self._keep(obs))

    def parts(self) -> list[np.ndarray]:
        return list(self._frames)


class FrameDrops(gym.Wrapper):
    """A capture chain that loses frames, for a real-time host: after each step, with
    probability `rate` (seeded generator `rng`), the frame is lost and the host moves on one
    more step with the same input held (the device's key stays down until its next decision);
    the observation is that second step's, the reward the sum of both. Counted in `dropped`.
    """

    def __init__(self, env: gym.Env, rate: float, rng: np.random.Generator) -> None:
        super().__init__(env)
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"drop rate = {rate}: must be in [0, 1)")
        self.rate, self.rng = rate, rng
        self.dropped = 0

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not (terminated or truncated) and self.rng.random() < self.rate:
            self.dropped += 1
            obs, again, terminated, truncated, info = self.env.step(action)
            reward = float(reward) + float(again)
        return obs, reward, terminated, truncated, info


class FrameStack(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Stack the last `k` observations along the last axis, oldest first.

    Images (the default): (H, W, 3) frames -> (H, W, 3k) uint8. ``flat=True`` (the CALF
    state augmentation, `trainer.lab.calf.augment`): each observation flattened to float32 -> one
    vector, bounds tiled from the inner space. After reset the stack holds k copies of the
    first frame, as the device's stack does. Behind `trainer.lab.calf.virtual_clock.NetworkDelay`
    every observation the link delivered this step is pushed (in delivery order, from
    ``info["net"]["arrived"]``); on any other environment, each one the environment returns.
    """

    def __init__(self, env: gym.Env, k: int = FRAME_STACK, *, flat: bool = False) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, k=k, flat=flat)
        gym.Wrapper.__init__(self, env)
        self.k = k
        self.frames = FrameBuffer(env.observation_space, k, flat)
        if flat:
            self.observation_space = gym.spaces.Box(self.frames.low, self.frames.high,
                                                    dtype=np.float32)
        else:
            h, w, c = env.observation_space.shape
            self.observation_space = gym.spaces.Box(0, 255, (h, w, c * k), np.uint8)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(**kwargs)
        self.frames.reset(obs)
        return self._stacked(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        net = info.get("net", {})
        for arrived in net["arrived"] if "arrived" in net else (obs,):
            self.frames.receive(arrived)
        return self._stacked(), reward, terminated, truncated, info

    def _stacked(self) -> np.ndarray:
        return np.concatenate(self.frames.parts(), axis=-1)


class MiniGridPixels(gym.ObservationWrapper):
    """MiniGrid's partial RGB view (7 tiles of 12 px = 84 px), without the mission string.

    `colour` (see `PixelObservation`) maps the view's colours: a host draws this view with
    each pixel repeated (`trainer.hosts.emulation.gym_host.ViewScreen`) and a nearest
    resample takes one of each back, so a capture chain's colour on the screen is exactly
    this colour on the view."""

    def __init__(self, env: gym.Env, tile_size: int = FRAME_SIZE // 7,
                 colour: ColourDraw | None = None) -> None:
        from minigrid.wrappers import ImgObsWrapper, RGBImgPartialObsWrapper

        super().__init__(ImgObsWrapper(RGBImgPartialObsWrapper(env, tile_size=tile_size)))
        self.observation_space = self.env.observation_space
        self.colour = ColourSchedule(colour)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        self.colour.reset()
        return super().reset(**kwargs)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        luts = self.colour.next_frame()
        return observation if luts is None else apply_luts(observation, luts)


class MujocoPixels(gym.ObservationWrapper):
    """A MuJoCo task's picture as the observation, rendered at (size, size) directly.

    Rendering decides what these tasks cost, so the scene is drawn without shadows,
    reflections, skybox, fog or haze, without multisampling and into a (size, size)
    offscreen buffer. The GL backend is MuJoCo's ``MUJOCO_GL`` (``egl`` unless set)."""

    def __init__(self, env: gym.Env, size: int = FRAME_SIZE) -> None:
        import mujoco

        super().__init__(env)
        model = env.unwrapped.model
        model.vis.quality.offsamples = 0  # read when the offscreen buffer is made
        model.vis.global_.offwidth = model.vis.global_.offheight = size
        viewer = env.unwrapped.mujoco_renderer._get_viewer("rgb_array")
        flags = mujoco.mjtRndFlag
        for flag in (flags.mjRND_SHADOW, flags.mjRND_REFLECTION, flags.mjRND_SKYBOX,
                     flags.mjRND_FOG, flags.mjRND_HAZE):
            viewer.scn.flags[flag] = 0
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        return np.ascontiguousarray(self.env.render())


PIXEL_TASKS = {
    "cartpole": "CartPole-v1",
    "pendulum": "Pendulum-v1",
    "minigrid-empty": "MiniGrid-Empty-8x8-v0",
    "minigrid-doorkey": "MiniGrid-DoorKey-8x8-v0",
    "walker2d": "Walker2d-v5",
    "hopper": "Hopper-v5",
}
MUJOCO_TASKS = ("walker2d", "hopper")

# Each rendered task's crop window, (frame height, width) and window in those pixels: where
# the task happens. CartPole draws everything (track, cart, pole upright or at the
# termination angle) in rows 172..314 of its 600x400 frame; the band is 168 rows, so the
# rows shrink exactly 2:1.
TASK_CROPS: dict[str, tuple[tuple[int, int], CropWindow]] = {
    "cartpole": ((400, 600), CropWindow(0, 160, 600, 168)),
}


def task_preprocess(task: str, filter: str = "nearest", crop: bool = False) -> Preprocess:
    """The preprocess of a task: `filter`, and with ``crop`` the task's `TASK_CROPS` window."""
    check_filter(filter)
    if task not in PIXEL_TASKS:
        raise ValueError(f"task {task!r} is unknown; known tasks: {', '.join(PIXEL_TASKS)}")
    if not crop:
        return Preprocess(filter)
    if task not in TASK_CROPS:
        raise ValueError(f"crop: task {task!r} has no crop window; tasks with one: "
                         f"{', '.join(TASK_CROPS)}")
    size, window = TASK_CROPS[task]
    return Preprocess(filter, window, size)


def make_mujoco_env(task: str, **kwargs: Any) -> gym.Env:
    """`MujocoPixels` on one of `MUJOCO_TASKS`; one-line errors (RuntimeError) without the
    ``mujoco`` extra or without a GL that renders headless (MuJoCo on EGL by default)."""
    backend = os.environ.get("MUJOCO_GL", "egl")
    try:
        import mujoco  # noqa: F401  (reads MUJOCO_GL)
    except ImportError:
        raise RuntimeError(f"task {task!r} needs MuJoCo: pip install -e '.[mujoco]'") from None
    except RuntimeError as exc:
        raise RuntimeError(f"task {task!r}: MUJOCO_GL={backend}: {exc}; use egl (headless), "
                           "osmesa or glfw") from None
    except Exception as exc:  # noqa: BLE001  (osmesa without libOSMesa: PyOpenGL's AttributeError)
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise RuntimeError(f"task {task!r}: MuJoCo cannot load its GL with MUJOCO_GL={backend} "
                           f"({reason}); use egl (headless) with libegl1 and Mesa") from None
    try:  # a context of our own first: a renderer that fails half-built complains on exit
        context = mujoco.GLContext(FRAME_SIZE, FRAME_SIZE)
        context.make_current()
        context.free()
        env = MujocoPixels(gym.make(PIXEL_TASKS[task], render_mode="rgb_array",
                                    width=FRAME_SIZE, height=FRAME_SIZE, **kwargs))
    except Exception as exc:  # noqa: BLE001  (GL failures surface as many exception types)
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise RuntimeError(f"task {task!r}: MuJoCo cannot render headless with MUJOCO_GL="
                           f"{backend} ({reason}); install EGL (libegl1, Mesa) or set MUJOCO_GL="
                           "osmesa") from None
    return env


def turn_based(task: str) -> bool:
    """Whether `task`'s host waits for each input (MiniGrid): a lost frame changes nothing
    there, so frame drops do not apply."""
    return PIXEL_TASKS.get(task, "").startswith("MiniGrid")


def make_pixel_env(task: str, frame_stack: int = FRAME_STACK, *, direct_render: bool = True,
                   preprocess: Preprocess | None = None, colour: ColourDraw | None = None,
                   drops: tuple[float, np.random.Generator] | None = None,
                   **kwargs: Any) -> gym.Env:
    """One of `PIXEL_TASKS` as (84, 84, 3*frame_stack) uint8 observations.

    ``direct_render=False`` keeps `PixelObservation` on its general path (for comparisons).
    `preprocess` (see `task_preprocess`) sets the filter and crop of rendered tasks; MiniGrid
    draws its view at 84x84 already and takes none but the default. `colour` draws an
    emulated capture colour (see `PixelObservation`), rendered tasks and MiniGrid only.
    `drops` = (rate, generator) loses frames below the stack (`FrameDrops`); real-time tasks
    only (a turn-based host, MiniGrid, waits for the next key, so a lost frame changes nothing).
    """
    if drops is not None and turn_based(task):
        raise ValueError(f"drops: {task} is turn-based; a lost frame changes nothing there")
    if task not in PIXEL_TASKS:
        raise ValueError(f"task {task!r} is unknown; known tasks: {', '.join(PIXEL_TASKS)}")
    env_id = PIXEL_TASKS[task]
    direct = env_id.startswith("MiniGrid") or task in MUJOCO_TASKS
    if direct and preprocess is not None and preprocess != Preprocess():
        raise ValueError(f"preprocess: {task} draws its 84x84 view directly; it takes no "
                         f"filter or crop (got {preprocess.to_dict()})")
    if task in MUJOCO_TASKS and colour is not None:
        raise ValueError(f"colour: {task} draws its 84x84 view directly; capture colour "
                         "applies to rendered tasks and MiniGrid's view only")
    if env_id.startswith("MiniGrid"):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)

        env: gym.Env = MiniGridPixels(gym.make(env_id, **kwargs), colour=colour)
    elif task in MUJOCO_TASKS:
        env = make_mujoco_env(task, **kwargs)
    else:
        env = PixelObservation(gym.make(env_id, render_mode="rgb_array", **kwargs),
                               direct=direct_render, preprocess=preprocess, colour=colour)
    if drops is not None:
        env = FrameDrops(env, *drops)
    return FrameStack(env, frame_stack)
