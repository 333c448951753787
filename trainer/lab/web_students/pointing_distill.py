"""MiniConv pointing students distilled from the DOM-reading teacher (`pinfactory webhost train`).

The scripted teacher (:class:`~trainer.hosts.webhost.scripted.ScriptedPolicy`) reads the page's DOM
and clicks; every frame before one of its clicks is labelled with the click point. A
:class:`PointingStudent` (MiniConv encoder + spatial-softmax head) is fitted to those points by
regression (behaviour cloning), then plays fresh episodes in BrowserEnv, its clicks going
through HID like the teacher's. The student is saved as a training run that `pinfactory export`
and `pinfactory serve` take, so the device plays the host with it.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from device.capture.conditions import COLOUR_KINDS
from shaders.spec import get_preset
from trainer.hosts.webhost.browser_env import BrowserEnv
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH
from trainer.hosts.webhost.scripted import ScriptedPolicy
from trainer.lab.distillation.state_distill import parse_augment
from trainer.lab.imitation import ImitationStudent, imitate
from trainer.lab.web_students.pointing_student import SpatialSoftmaxHead, folded, save_student_run
from trainer.library.miniconv import MiniConvEncoder

OBS_SIZE = (84, 84)
POINTING_EVAL_SEED = 10_000  # evaluation seeds start here; training seeds are 0..episodes-1
MAX_DECISIONS = 20


class PointingStudent(nn.Module):
    """MiniConv encoder (the device part) + a spatial-softmax head
    (:class:`~trainer.lab.web_students.pointing_student.SpatialSoftmaxHead`: the expected cell
    position as the click point in -1..1), always computing what the device will compute on the raw
    frame.

    The first conv is trained in the inverted frame's terms: its parameters are a layer over
    1 - x (the page is mostly white, so such a layer starts inside its [0, 1] store range,
    where the clamp passes gradients), and the encoder runs on the raw frame with that layer
    folded (:func:`~trainer.lab.web_students.pointing_student.folded`), which is exactly the layer
    over 1 - x padded with ones. There is nothing to repair after training: :meth:`sync` writes the
    folded layer into the encoder that is saved."""

    def __init__(self, size: tuple[int, int] = OBS_SIZE, sharpness: float = 10.0,
                 modes: int = 1, preset: str = "miniconv-4") -> None:
        super().__init__()
        spec = dataclasses.replace(get_preset(preset), frame_stack=1, height=size[0],
                                   width=size[1])
        self.encoder = MiniConvEncoder(spec)
        self.head = SpatialSoftmaxHead(spec.output_shape, sharpness, modes)
        conv = self.encoder.layers[0].conv
        self.inv_weight = nn.Parameter(conv.weight.detach().clone())
        self.inv_bias = nn.Parameter(conv.bias.detach().clone())
        conv.weight.requires_grad_(False)
        conv.bias.requires_grad_(False)

    def first_layer(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The raw-frame (weight, bias) of the first conv."""
        return folded(self.inv_weight, self.inv_bias, self.encoder.layers[0].input_channels)

    def sync(self) -> None:
        """Write the folded first layer into the encoder (before saving it)."""
        conv = self.encoder.layers[0].conv
        with torch.no_grad():
            w, b = self.first_layer()
            conv.weight.copy_(w)
            conv.bias.copy_(b)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.permute(0, 3, 1, 2).float() / 255.0
        w, b = self.first_layer()
        features = functional_call(self.encoder, {"layers.0.conv.weight": w,
                                                  "layers.0.conv.bias": b}, (x,))
        return self.head(features)


@dataclass(frozen=True)
class WebDistillConfig:
    """What `pinfactory webhost train` takes (see docs/webhost.md, "Pixel policies")."""

    task: str = "click-test"
    episodes: int = 600      # teacher-labelled training episodes, seeds 0..episodes-1
    eval_episodes: int = 100  # fresh seeds from POINTING_EVAL_SEED; 0 skips the evaluation
    epochs: int = 40
    lr: float = 3e-3
    size: tuple[int, int] = OBS_SIZE
    decisions: int = 1       # clicks per episode at most (2 for click-collapsible)
    modes: int = 1           # the head's pointing modes
    preset: str = "miniconv-4"
    seed: int = 0
    augment: str | None = None  # capture colour in the fit: "default" or a list of COLOUR_AUGMENT

    def __post_init__(self) -> None:
        checks = [("episodes", self.episodes, 1, 100_000),
                  ("eval_episodes", self.eval_episodes, 0, 100_000),
                  ("epochs", self.epochs, 1, 10_000),
                  ("decisions", self.decisions, 1, MAX_DECISIONS),
                  ("modes", self.modes, 1, 8)]
        for name, value, low, high in checks:
            if not low <= value <= high:
                raise ValueError(f"{name} = {value}: out of range {low}..{high}")
        if not 0 < self.lr <= 1:
            raise ValueError(f"lr = {self.lr}: out of range (0, 1]")
        check_size(self.size)
        get_preset(self.preset)  # an unknown preset names the known ones
        if self.augment is not None:
            colour_kinds(self.augment)


#: What a pointing student's fit can augment: a capture chain's colour (the kinds of
#: `device.capture.conditions.random_colour_luts`). Geometry (a shift) would move the picture
#: under its click label, and a single frame has nothing to repeat.
COLOUR_AUGMENT = COLOUR_KINDS


def colour_kinds(text: str) -> tuple[str, ...]:
    """``"default"`` (every one of COLOUR_AUGMENT) or a comma-separated list of them."""
    return parse_augment(text, COLOUR_AUGMENT, COLOUR_AUGMENT, " (all of them)")


class ColourAugmentedFrames:
    """The training observations made again from their captures with a capture chain's colour
    (each sample, each epoch, a fresh draw: `random_colour_luts`, each kind with probability
    0.5), mapped before the resize, where a chain applies it, then through the same
    preprocess as the environment's (`preprocess_frame`, its filter, to ``size``)."""

    def __init__(self, captures: list[np.ndarray], size: tuple[int, int], filter: str,
                 kinds: tuple[str, ...], seed: int) -> None:
        self.captures, self.size, self.filter, self.kinds = captures, size, filter, kinds
        self.rng = np.random.default_rng([seed, 0xC010])

    def epoch(self) -> np.ndarray:
        """Every observation once, each with its own colour draw: (N, H, W, 3) uint8."""
        from device.capture.conditions import apply_luts, random_colour_luts
        from shaders.preprocess import preprocess_frame

        h, w = self.size
        out = []
        for capture in self.captures:
            luts = random_colour_luts(self.rng, self.kinds)
            frame = capture if luts is None else apply_luts(capture, luts)
            out.append(preprocess_frame(frame, h, w, None, self.filter)[..., :3])
        return np.stack(out)


def check_size(size: tuple[int, int]) -> tuple[int, int]:
    """``size`` (H, W) if it fits the task area (16..210 by 16..160), else ValueError."""
    h, w = size
    if not (16 <= h <= TASK_HEIGHT and 16 <= w <= TASK_WIDTH):
        raise ValueError(f"size = {h}x{w}: height must be in 16..{TASK_HEIGHT}, width in "
                         f"16..{TASK_WIDTH}")
    return h, w


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` -> (H, W), checked by :func:`check_size`."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size = {text!r}: expected HxW, e.g. 84x84") from None
    return check_size((h, w))


def fit_pointing_student(student: PointingStudent, x: torch.Tensor, y: torch.Tensor, epochs: int,
                         lr: float, log: Any = None,
                         augmented: ColourAugmentedFrames | None = None) -> list[float]:
    """Regress the student's click points on the teacher's (Adam, batches of 64); each
    epoch's mean squared error. ``log(text)`` hears every tenth epoch's error. With
    ``augmented`` each epoch fits its observations made again with a fresh colour draw."""
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    errors = []
    for epoch in range(epochs):
        if augmented is not None:
            x = torch.from_numpy(augmented.epoch())
        perm = torch.randperm(len(x))
        total = 0.0
        for i in range(0, len(x), 64):
            idx = perm[i:i + 64]
            loss = nn.functional.mse_loss(student(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        errors.append(total / len(x))
        if log is not None and (epoch % 10 == 9 or epoch == epochs - 1):
            log(f"epoch {epoch + 1}/{epochs}: mse {errors[-1]:.4f}")
    return errors


def collect(env: BrowserEnv, teacher: ScriptedPolicy, seeds: range, decisions: int = 1,
            captures: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """The observation before each of the teacher's clicks, its click points, and the
    teacher's success, playing each seed for at most ``decisions`` actions. With a
    ``captures`` list, each observation's capture (`BrowserEnv.last_capture`) is appended."""
    obs_list, targets, wins = [], [], 0
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        teacher.reset()
        for _ in range(decisions):
            action = teacher.act(info)
            if action[2] > 0:
                obs_list.append(obs)
                targets.append(action[:2])
                if captures is not None:
                    captures.append(env.last_capture.copy())
            obs, reward, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        wins += reward > 0
    if not obs_list:
        raise RuntimeError(f"the teacher clicked nowhere in {len(seeds)} episodes of "
                           f"{env.host.task!r}: nothing to learn from")
    return np.stack(obs_list), np.stack(targets).astype(np.float32), wins / len(seeds)


def click(net: nn.Module, obs: np.ndarray) -> np.ndarray:
    """``net``'s absolute click action at the point it reads from ``obs`` ((H, W, 3) uint8)."""
    with torch.no_grad():
        xy = net(torch.from_numpy(obs[None])).numpy()[0]
    return np.array([xy[0], xy[1], 1.0], np.float32)


def evaluate(env: BrowserEnv, student: nn.Module, seeds: range, decisions: int = 1) -> float:
    """The student's success, each seed played for at most ``decisions`` clicks."""
    wins = 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        for _ in range(decisions):
            obs, reward, terminated, truncated, _ = env.step(click(student, obs))
            if terminated or truncated:
                break
        wins += reward > 0
    return wins / len(seeds)


def distill_env(host: Any, cfg: WebDistillConfig) -> BrowserEnv:
    """BrowserEnv on ``host`` as the student sees and acts: the task area at ``cfg.size``
    through the device's area filter, absolute clicks, ``cfg.decisions`` steps."""
    return BrowserEnv(host=host, obs_size=cfg.size, filter="area", action="absolute",
                      max_steps=cfg.decisions)


def train_student(env: BrowserEnv, cfg: WebDistillConfig, out: str | Path,
                  log: Any = None) -> dict[str, Any]:
    """Label ``cfg.episodes`` teacher episodes, fit a student, save it as a run in ``out``
    and (``cfg.eval_episodes`` > 0) play it on fresh seeds. The summary it returns (also in
    the run's train.json under ``web_distill``) has the run, the labelled clicks, the teacher's
    success on the training episodes, the student's on the evaluation ones, and the times."""
    torch.manual_seed(cfg.seed)

    class Cloning(ImitationStudent):  # behaviour cloning: one round, the teacher alone
        def collect(self, index: int, beta: float) -> int:
            t0 = time.perf_counter()
            self.captures: list[np.ndarray] | None = [] if cfg.augment else None
            self.obs, self.targets, self.teacher_success = collect(
                env, ScriptedPolicy(env), range(cfg.episodes), cfg.decisions, self.captures)
            self.collect_s = time.perf_counter() - t0
            if log is not None:
                log(f"labelled {len(self.obs)} clicks in {cfg.episodes} episodes "
                    f"({self.collect_s:.1f} s), teacher success {self.teacher_success:.0%}")
            self.student = PointingStudent(cfg.size, modes=cfg.modes, preset=cfg.preset)
            return len(self.obs)

        def fit(self, index: int) -> list[float]:
            t0 = time.perf_counter()
            augmented = None if self.captures is None else ColourAugmentedFrames(
                self.captures, cfg.size, env.filter, colour_kinds(cfg.augment or ""), cfg.seed)
            errors = fit_pointing_student(self.student, torch.from_numpy(self.obs),
                                          torch.from_numpy(self.targets), cfg.epochs, cfg.lr, log,
                                          augmented)
            self.student.sync()
            self.fit_s = time.perf_counter() - t0
            return errors

    cloning = Cloning()
    (done,) = imitate(cloning, rounds=1)
    obs, errors, student = cloning.obs, done.losses, cloning.student
    teacher_success, collect_s, fit_s = cloning.teacher_success, cloning.collect_s, cloning.fit_s
    summary: dict[str, Any] = {
        "task": env.host.task, "run": str(out), "labelled_clicks": len(obs),
        "teacher_success": teacher_success, "first_epoch_mse": round(errors[0], 6),
        "last_epoch_mse": round(errors[-1], 6),
        "collect_s": round(collect_s, 2), "fit_s": round(fit_s, 2),
        "config": {**dataclasses.asdict(cfg), "size": list(cfg.size)}}
    if cfg.eval_episodes:
        t0 = time.perf_counter()
        seeds = range(POINTING_EVAL_SEED, POINTING_EVAL_SEED + cfg.eval_episodes)
        summary["student_success"] = evaluate(env, student, seeds, cfg.decisions)
        summary["eval_episodes"] = cfg.eval_episodes
        summary["eval_s"] = round(time.perf_counter() - t0, 2)
    save_student_run(student.encoder, student.head, out, preprocess=env.preprocess,
                     origin=env.origin, screen=env.screen,
                     task_size=(TASK_WIDTH, TASK_HEIGHT), task=env.host.task,
                     extra={"decisions": cfg.decisions, "web_distill": summary})
    return summary
