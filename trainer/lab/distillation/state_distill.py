"""Learning from a privileged teacher: a state policy trained with SB3, imitated from pixels.

``pinfactory train --teacher state`` runs, for a task whose environment exposes its true state:

1. **teacher**: a policy on the state observation: for CartPole a linear controller that
   still balances with observation noise the size of a pixel estimate's (`trainer.
   linear_teacher`: a teacher the student can imitate; a PPO teacher's students averaged about
   120 of 500), for Pendulum, Walker2d and Hopper SAC (MuJoCo's state: qpos without the x
   position, and qvel, the state environment's observation) trained until its return reaches
   the target or its budget ends, for MiniGrid the omniscient planner on the full grid
   (`trainer.lab.distillation.grid_teacher`, no training);
2. **DAgger**: the pixel student — the very policy ``pinfactory train`` builds (MiniConv
   encoder + SB3 actor-critic head), so ``export``, ``serve`` and ``demo`` take it unchanged —
   is rolled out on the pixel task, each step acted by the teacher with probability beta (1 in
   the first round, halved each round) and by the student otherwise; every visited pixel
   observation is labelled with the teacher's action on the matching state, added to the
   dataset, and the student is fitted to the whole dataset by cross-entropy (discrete actions)
   or by regressing its Gaussian mean onto the teacher's action (continuous ones), plus
   (`DistillConfig.state_loss`) a linear probe on its features regressing the standardised
   true state, used in training only, which makes the encoder see velocities;
3. **fine-tuning** (optional): PPO/A2C from the distilled weights.

The student sees exactly the observations of ``trainer.library.pixel_envs.make_pixel_env``: the
frames the device's preprocess pass computes, stacked as the device stacks them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from trainer.lab.distillation.task_states import (  # noqa: F401  (re-exported: the recipes distillation uses)
    STATE_TEACHERS,
    StateTeacher,
    cartpole_state,
    mujoco_state,
    pendulum_state,
)
from trainer.lab.imitation import ImitationRound, ImitationStudent, imitate
from trainer.library.sb3_logs import without_stray_logs
from trainer.library.training import (
    EVAL_SEED,
    StopRequest,
    TrainConfig,
    build_model,
    check_out_dir,
    save_run,
)

log = logging.getLogger(__name__)

TEACHERS = ("state",)
# students are fitted through an actor-critic policy's action distribution
STUDENT_ALGOS = ("ppo", "a2c")


@dataclass
class DistillConfig:
    """The teacher and DAgger settings (the student's are a `TrainConfig`, whose ``steps``
    are the pixel steps labelled over all rounds)."""

    teacher: str = "state"
    teacher_steps: int = 300_000  # the most; training stops at the teacher's target return
    # a teacher an earlier run of the same task saved (its teacher.zip or teacher.json), used
    # instead of training one
    teacher_file: str | None = None
    # let teacher_file be SB3's .zip alone (a pickle: it runs code when loaded)
    trust_pickle: bool = False
    rounds: int = 6
    epochs: float = 6.0  # gradient passes per round, counted in that round's new samples
    batch_size: int = 64
    learning_rate: float = 3e-4
    beta_decay: float = 0.5  # beta of round i = beta_decay ** i
    n_envs: int = 8  # pixel environments rolled out side by side
    soft_targets: bool = False  # discrete: the teacher's probabilities, not its choice
    # weight of the auxiliary loss: the student's features regress the (standardised) true
    # state through a linear probe used only in training, which makes the encoder see
    # velocities; 0 turns it off
    state_loss: float = 1.0
    eval_episodes: int = 5  # student and teacher episodes evaluated per round
    finetune_steps: int = 0
    filter: str = "nearest"  # the preprocess filter: nearest or area (trainer.library.pixel_envs)
    crop: bool = False  # the task's crop window (trainer.library.pixel_envs.TASK_CROPS)
    # capture augmentation (`CaptureAugment`): a comma-separated list of AUGMENTATIONS, or
    # "default" (DEFAULT_AUGMENT); the colour kinds are drawn into the rollouts' rendered
    # frames before the resize, the others applied to each fitted minibatch; None (the
    # default) fits the frames as rendered, exactly as before
    augment: str | None = None

    def preprocess(self, task: str) -> Any:
        """The `shaders.preprocess.Preprocess` the student's frames go through."""
        from trainer.library.pixel_envs import task_preprocess

        return task_preprocess(task, self.filter, self.crop)

    def validate(self, student: TrainConfig) -> None:
        """One line naming the field, the value and the limit for any bad setting."""
        student.validate()
        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher = {self.teacher!r}: must be one of {', '.join(TEACHERS)}")
        if student.task not in STATE_TEACHERS:
            raise ValueError(f"task {student.task!r} has no state teacher (tasks with one: "
                             f"{', '.join(STATE_TEACHERS)})")
        if self.teacher_file is not None and not Path(self.teacher_file).is_file():
            raise ValueError(f"teacher_file = {self.teacher_file!r}: not found")
        if student.algo not in STUDENT_ALGOS:
            raise ValueError(f"--teacher state: algo = {student.algo!r}: the student must be "
                             f"{' or '.join(STUDENT_ALGOS)} (an actor-critic policy)")
        for name in ("teacher_steps", "rounds", "batch_size", "n_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)}: must be >= 1")
        for name in ("finetune_steps", "eval_episodes", "state_loss"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be >= 0")
        for name in ("epochs", "learning_rate"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be > 0")
        if not 0 <= self.beta_decay <= 1:
            raise ValueError(f"beta_decay = {self.beta_decay}: must be in [0, 1]")
        self.preprocess(student.task)  # a bad filter or crop, in one line
        if self.augment is not None:
            from trainer.library.pixel_envs import turn_based

            kinds = CaptureAugment.parse(self.augment).kinds  # an unknown one, in one line
            if "drop" in kinds and turn_based(student.task):
                raise ValueError(f"augment = {self.augment!r}: drop: {student.task} is "
                                 "turn-based; a lost frame changes nothing there")
        if student.steps < self.rounds:
            raise ValueError(f"steps = {student.steps}: must be >= rounds ({self.rounds}), "
                             "one labelled step per round at least")


@dataclass
class RoundStats:
    """One DAgger round: what was gathered, the fit's loss, and both policies' returns."""

    round: int
    beta: float
    samples: int  # dataset size after the round
    loss_first: float  # mean loss of the round's first tenth of updates
    loss: float  # mean loss of the round's last tenth of updates
    student_return: float
    teacher_return: float
    seconds: float  # the whole round, its evaluation included
    train_seconds: float = 0.0  # collecting and fitting only


@dataclass
class DistillResult:
    """A finished distillation: the student (SB3 model), the teacher and the history."""

    student: Any
    teacher: Any
    out: Path
    teacher_return: float
    teacher_steps: int
    student_return: float
    rounds: list[RoundStats]
    resumed_from: int = 0  # labelled steps done before a resumed run went on
    final_eval: dict[str, Any] | None = None  # with eval_every (EvalResult.to_dict)
    best: dict[str, Any] | None = None
    checkpoints: list[Path] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        """Labelled pixel steps per second of collecting and fitting (evaluation excluded)."""
        seconds = sum(r.train_seconds for r in self.rounds)
        return self.rounds[-1].samples / seconds if self.rounds and seconds > 0 else float("nan")

    def summary(self) -> dict[str, Any]:
        return {"teacher_return": self.teacher_return,
                "teacher_steps_trained": self.teacher_steps,
                "student_return": self.student_return,
                "steps_per_s": self.steps_per_s,
                "rounds": [asdict(r) for r in self.rounds]}


def play(make_env: Callable[[], Any], act: Callable[[list[Any], np.ndarray], np.ndarray],
         episodes: int, seed: int, n_envs: int = 8) -> list[float]:
    """Returns of ``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...), ``n_envs`` side by
    side; ``act(envs, observations)`` gives one action per env."""
    envs = [make_env() for _ in range(min(n_envs, episodes))]
    returns: list[float] = []
    live: list[tuple[Any, Any, float]] = []  # (env, observation, return so far)
    for started, env in enumerate(envs):
        live.append((env, env.reset(seed=seed + started)[0], 0.0))
    started = len(envs)
    try:
        while live:
            actions = act([env for env, _, _ in live], np.stack([obs for _, obs, _ in live]))
            stepped = []
            for (env, _, total), action in zip(live, actions, strict=True):
                obs, reward, terminated, truncated, _ = env.step(_env_action(action))
                total += float(reward)
                if not (terminated or truncated):
                    stepped.append((env, obs, total))
                    continue
                returns.append(total)
                if started < episodes:
                    stepped.append((env, env.reset(seed=seed + started)[0], 0.0))
                    started += 1
            live = stepped
    finally:
        for env in envs:
            env.close()
    return returns


def _env_action(action: np.ndarray) -> Any:
    return int(action) if np.ndim(action) == 0 else np.asarray(action, dtype=np.float32)


def train_teacher(task: str, max_steps: int, seed: int = 0, out: Path | None = None,
                  progress: bool = True, eval_episodes: int = 5) -> tuple[Any, float, int]:
    """A policy on ``task``'s state environment, trained until its deterministic mean return
    reaches the task's target (an SB3 one in chunks, evaluated after each); returns (model,
    return, steps)."""
    from stable_baselines3.common.env_util import make_vec_env

    from trainer.library.progress import ProgressBar
    from trainer.library.training import algo_class

    recipe = STATE_TEACHERS[task]
    if recipe.algo == "planner":
        from trainer.lab.distillation.grid_teacher import GridPlannerTeacher

        teacher = GridPlannerTeacher()
        score = float(np.mean(teacher_returns(teacher, task, eval_episodes, seed)))
        log.info("teacher: the omniscient planner on %s's full grid, return %.3f (not trained)",
                 task, score)
        return teacher, score, 0
    if recipe.algo == "linear":
        from trainer.lab.distillation.linear_teacher import LinearTeacher, train_linear_teacher

        if "gains" in recipe.kwargs:
            teacher, steps = LinearTeacher(np.asarray(recipe.kwargs["gains"], np.float32)), 0
        else:
            teacher, _, steps = train_linear_teacher(recipe.env_id, recipe.kwargs["noise"],
                                                     recipe.target, max_steps, seed=seed)
        score = float(np.mean(teacher_returns(teacher, task, eval_episodes, seed)))
        how = f"after {steps} training steps" if steps else "(fixed gains, not trained)"
        log.info("teacher: linear on %s state, return %.1f %s", task, score, how)
        return teacher, score, steps
    env = make_vec_env(recipe.env_id, n_envs=recipe.n_envs, seed=seed)
    model = without_stray_logs(algo_class(recipe.algo)(
        "MlpPolicy", env, seed=seed, verbose=0, device="cpu",
        tensorboard_log=str(out) if out else None, **recipe.kwargs))
    score, steps = float("-inf"), 0
    with ProgressBar(max_steps, f"teacher ({recipe.algo.upper()} on state)", enabled=progress,
                     leave=False) as bar:
        while steps < max_steps:
            chunk = min(recipe.chunk, max_steps - steps)
            model.learn(chunk, reset_num_timesteps=steps == 0, tb_log_name="teacher")
            steps = model.num_timesteps
            bar.update_to(steps)
            score = float(np.mean(teacher_returns(model, task, eval_episodes, seed)))
            bar.note(ret=f"{score:.1f}")
            if score >= recipe.target:
                break
    env.close()
    log.info("teacher: %s on %s state, return %.1f after %d steps", recipe.algo.upper(),
             task, score, steps)
    return model, score, steps


def load_teacher(task: str, path: str | Path, eval_episodes: int = 5,
                 seed: int = 0, trust_pickle: bool = False) -> tuple[Any, float, int]:
    """A teacher an earlier ``--teacher state`` run of ``task`` saved (`teacher_file`), as
    `train_teacher` returns one (its steps 0: none trained here); ValueError in one line for a
    file of the wrong kind or for another task. An SB3 teacher is read from ``teacher.json``
    + ``teacher.safetensors`` (`trainer.library.run_files`); its ``teacher.zip`` alone, a pickle,
    only with ``trust_pickle``."""
    import json

    recipe = STATE_TEACHERS[task]
    name = f"teacher_file = {str(path)!r}"
    if recipe.algo in ("linear", "planner"):
        from trainer.lab.distillation.grid_teacher import GridPlannerTeacher
        from trainer.lab.distillation.linear_teacher import LinearTeacher

        teacher_class = LinearTeacher if recipe.algo == "linear" else GridPlannerTeacher
        try:
            saved = json.loads(Path(path).read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{name}: not a teacher.json ({exc})") from None
        kind = teacher_class.kind
        if not isinstance(saved, dict) or saved.get("type") != kind:
            raise ValueError(f"{name}: not a {kind} teacher, which is what {task} takes")
        teacher: Any = teacher_class.from_saved(saved)
        if recipe.algo == "linear" and len(teacher.gains) != recipe.state_size():
            raise ValueError(f"{name}: {len(teacher.gains)} gains, {task}'s state has "
                             f"{recipe.state_size()} values")
    else:
        from trainer.library.run_files import PickleRefused, load_policy

        try:
            teacher = load_policy(path, trust_pickle=trust_pickle, algo=recipe.algo)
        except PickleRefused as exc:
            raise ValueError(f"{name}: {str(exc).split(': ', 1)[-1]}") from None
        except Exception as exc:  # SB3 raises whatever its zip reader meets
            raise ValueError(f"{name}: not a Stable-Baselines3 {recipe.algo.upper()} model "
                             f"({type(exc).__name__}: {exc})") from None
        want = (recipe.state_size(),)
        if teacher.observation_space.shape != want:
            raise ValueError(f"{name}: the model observes {teacher.observation_space}, "
                             f"{task}'s state is {want}")
    score = float(np.mean(teacher_returns(teacher, task, eval_episodes, seed)))
    log.info("teacher: loaded from %s, return %.1f on %s's state", path, score, task)
    return teacher, score, 0


def teacher_returns(teacher: Any, task: str, episodes: int, seed: int = 0) -> list[float]:
    """The teacher's deterministic returns on the state environment, evaluation seeds."""
    recipe = STATE_TEACHERS[task]

    def act(envs: list[Any], obs: np.ndarray) -> np.ndarray:
        return teacher_actions(teacher, envs, obs)

    return play(recipe.make_env, act, episodes, EVAL_SEED + seed)


def teacher_actions(teacher: Any, envs: list[Any], states: np.ndarray) -> np.ndarray:
    """The teacher's deterministic action for each environment: a planner reads the
    environments themselves, a policy the batch of their ``states``."""
    if hasattr(teacher, "act_in"):
        return teacher.act_in(envs)
    return teacher.predict(states, deterministic=True)[0]


def student_returns(student: Any, task: str, episodes: int, seed: int = 0,
                    preprocess: Any = None) -> list[float]:
    """The student's deterministic returns on the pixel task, evaluation seeds."""
    from trainer.library.pixel_envs import make_pixel_env

    def act(envs: list[Any], obs: np.ndarray) -> np.ndarray:
        return student.predict(obs.transpose(0, 3, 1, 2), deterministic=True)[0]

    return play(lambda: make_pixel_env(task, preprocess=preprocess), act, episodes,
                EVAL_SEED + seed)


class Dataset:
    """Aggregated pixel observations (uint8, channel-first), the teacher's targets (its choice
    one-hot or its probabilities for discrete actions, its actions for continuous ones) and
    the true states."""

    def __init__(self, capacity: int, obs_shape: Sequence[int], target_shape: Sequence[int],
                 state_size: int) -> None:
        self.obs = np.empty((capacity, *obs_shape), np.uint8)
        self.targets = np.empty((capacity, *target_shape), np.float32)
        self.states = np.empty((capacity, state_size), np.float32)
        self.size = 0

    def add(self, obs: np.ndarray, targets: np.ndarray, states: np.ndarray) -> None:
        n = min(len(obs), len(self.obs) - self.size)
        self.obs[self.size:self.size + n] = obs[:n]
        self.targets[self.size:self.size + n] = targets[:n]
        self.states[self.size:self.size + n] = states[:n]
        self.size += n

    def state_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation (at least 1e-3) of the states gathered so far."""
        states = self.states[:self.size]
        return states.mean(0), np.maximum(states.std(0), 1e-3)


def teacher_targets(teacher: Any, states: np.ndarray, n_actions: int | None,
                    soft: bool = False, envs: list[Any] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The teacher's (deterministic actions, imitation targets) on a batch of states (and
    their environments, for a planner): for ``n_actions`` discrete actions its choice
    one-hot, or with ``soft`` its probabilities."""
    import torch

    actions = teacher_actions(teacher, envs or [], states)
    if n_actions is None:
        return actions, np.asarray(actions, np.float32)
    if not soft or not hasattr(teacher, "policy"):  # linear, planner: no probabilities
        return actions, np.eye(n_actions, dtype=np.float32)[actions]
    with torch.no_grad():
        obs, _ = teacher.policy.obs_to_tensor(states)
        probs = teacher.policy.get_distribution(obs).distribution.probs
    return actions, probs.cpu().numpy().astype(np.float32)


class RoundInterrupted(Exception):
    """A DAgger round stopped part-way (Ctrl-C): what it gathered is dropped."""


class DaggerRollout:
    """``n_envs`` pixel environments whose state carries over from round to round."""

    def __init__(self, task: str, n_envs: int, seed: int, soft: bool = False,
                 preprocess: Any = None, augment: CaptureAugment | None = None) -> None:
        from trainer.library.pixel_envs import make_pixel_env

        self.task = task
        self.soft = soft
        self.state = STATE_TEACHERS[task].state
        self.envs = [make_pixel_env(task, preprocess=preprocess,
                                    colour=None if augment is None else augment.colour(seed, i),
                                    drops=None if augment is None else augment.drops(seed, i))
                     for i in range(n_envs)]
        self.obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)])
        self.rng = np.random.default_rng(seed)

    def collect(self, steps: int, beta: float, teacher: Any, student: Any,
                stop: Callable[[], bool] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``steps`` visited observations (channel-first) with the teacher's targets on each
        one's state, and the states; each step is acted by the teacher with probability
        ``beta``. `RoundInterrupted` when ``stop()`` turns true."""
        n_actions = getattr(self.envs[0].action_space, "n", None)
        observations, labels, visited = [], [], []
        while sum(len(o) for o in observations) < steps:
            if stop is not None and stop():
                raise RoundInterrupted
            states = np.stack([self.state(env.unwrapped) for env in self.envs])
            obs = self.obs.transpose(0, 3, 1, 2).copy()  # self.obs is overwritten below
            expert, targets = teacher_targets(teacher, states, n_actions, self.soft,
                                              self.envs)
            observations.append(obs)
            labels.append(targets)
            visited.append(states)
            acted = expert
            if beta < 1:
                own = student.predict(obs, deterministic=True)[0]
                pick = self.rng.random(len(self.envs)) < beta
                acted = np.where(pick.reshape(-1, *[1] * (own.ndim - 1)), expert, own)
            for i, (env, action) in enumerate(zip(self.envs, acted, strict=True)):
                obs_i, _, terminated, truncated, _ = env.step(_env_action(action))
                if terminated or truncated:
                    obs_i, _ = env.reset()
                self.obs[i] = obs_i
        return (np.concatenate(observations)[:steps], np.concatenate(labels)[:steps],
                np.concatenate(visited)[:steps])

    def close(self) -> None:
        for env in self.envs:
            env.close()


def imitation_and_state_loss(policy: Any, probe: Any, obs: Any, targets: Any, states: Any,
                             discrete: bool, weight: float) -> tuple[Any, Any]:
    """(imitation loss, that plus ``weight`` times the mean squared error of ``probe`` on the
    student's features to the standardised ``states``), the actor's features computed once."""
    features = policy.extract_features(obs, policy.pi_features_extractor)
    latent = policy.mlp_extractor.forward_actor(features)
    dist = policy._get_action_dist_from_latent(latent).distribution
    if discrete:
        loss = -(targets * dist.logits).sum(dim=1).mean()  # logits are log-probabilities
    else:
        loss = ((dist.mean - targets) ** 2).sum(dim=1).mean()
    if probe is None or not weight:
        return loss, loss
    return loss, loss + weight * ((probe(features) - states) ** 2).mean()


def parse_augment(text: str, allowed: tuple[str, ...], default: tuple[str, ...],
                  default_note: str = "") -> tuple[str, ...]:
    """An ``augment`` setting: ``"default"`` (`default`) or a comma-separated list of `allowed`
    kinds; ValueError in one line naming the setting, its value and the choices."""
    kinds = default if text.strip() == "default" else tuple(
        k.strip() for k in text.split(",") if k.strip())
    if not kinds or any(k not in allowed for k in kinds):
        raise ValueError(f"augment = {text!r}: a comma-separated list of {', '.join(allowed)}, "
                         f"or 'default'{default_note}")
    return kinds


#: What `CaptureAugment` can do (see its docstring).
AUGMENTATIONS = ("shift", "range", "gamma", "gain", "noise", "repeat", "drop")
#: The set ``augment="default"`` names (why these: docs/benchmarks.md, robustness section).
DEFAULT_AUGMENT = ("shift", "range", "gamma", "gain", "noise")


@dataclass(frozen=True)
class CaptureAugment:
    """Capture conditions as augmentation, each where a capture chain applies it.

    The colour kinds act on the rendered picture, before the resize (`colour`, given to the
    DAgger rollout's environments, `trainer.library.pixel_envs.PixelObservation`):

    - ``range``, ``gamma``, ``gain``: with probability `p` each, the lookup tables of
      `device.capture.conditions.random_colour_luts` (`QuantRange` in a random direction,
      `Gamma` within +-0.3, `Gain` within +-10% per channel), composed exactly into one
      table per colour, drawn per episode and every `trainer.library.pixel_envs.COLOUR_EVERY`
      frames.

    ``drop`` acts on the rollouts too: each rollout environment loses frames at `drop_rate`
    (`trainer.library.pixel_envs.FrameDrops`: the host moves on one more step with the input
    held, and the stack receives only the second frame), so DAgger visits, and the teacher
    labels, the states after a lost frame as the device meets them. Real-time tasks only. (On
    pixel CartPole it did not make the student hold lost frames better: docs/benchmarks.md,
    the robustness section.)

    The others act on each fitted (B, 3k, H, W) uint8 minibatch (``__call__``), per sample,
    the same draw for every frame of a stack (a capture condition lasts longer than a stack):

    - ``shift``: DrQ's random shift, the stack padded by `pad` pixels (edge replicated) and
      cropped back at a random offset (a window moved or scaled a little);
    - ``noise``: with probability `p`, Gaussian noise of a standard deviation drawn up to
      `sigma` (`SensorNoise`'s rounding);
    - ``repeat``: with probability `p`, one frame of the stack replaced by the one before it
      (a repeated capture).

    All draws come from seeded generators, so a seeded distillation stays reproducible.
    """

    kinds: tuple[str, ...] = DEFAULT_AUGMENT
    pad: int = 4
    p: float = 0.5
    sigma: float = 3.0
    drop_rate: float = 0.1

    @classmethod
    def parse(cls, text: str) -> CaptureAugment:
        """``"default"`` or a comma-separated list of AUGMENTATIONS; ValueError in one line."""
        return cls(parse_augment(text, AUGMENTATIONS, DEFAULT_AUGMENT))

    def colour(self, seed: int, index: int) -> Callable[[], np.ndarray | None] | None:
        """The colour draw of rollout environment `index` (None without a colour kind)."""
        from device.capture.conditions import COLOUR_KINDS, random_colour_luts

        kinds = tuple(k for k in self.kinds if k in COLOUR_KINDS)
        if not kinds:
            return None
        rng = np.random.default_rng([seed, index, 0xC010])
        return lambda: random_colour_luts(rng, kinds, self.p)

    def drops(self, seed: int, index: int) -> tuple[float, np.random.Generator] | None:
        """Rollout environment `index`'s frame drops (rate, generator); None without ``drop``."""
        if "drop" not in self.kinds:
            return None
        return self.drop_rate, np.random.default_rng([seed, index, 0xD209])

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A fresh copy of the (B, 3k, H, W) uint8 batch `obs` with the minibatch kinds."""
        out = obs.copy()
        b, c, h, w = obs.shape
        if "repeat" in self.kinds and c > 3:
            for i in np.flatnonzero(rng.random(b) < self.p):
                k = int(rng.integers(1, c // 3))
                out[i, 3 * k:3 * k + 3] = out[i, 3 * k - 3:3 * k]
        if "noise" in self.kinds:
            chosen = np.flatnonzero(rng.random(b) < self.p)
            if len(chosen):
                sigma = rng.uniform(0.0, self.sigma, len(chosen)).astype(np.float32)
                noise = rng.standard_normal((len(chosen), c, h, w), dtype=np.float32)
                noisy = out[chosen] + noise * sigma[:, None, None, None] + np.float32(0.5)
                out[chosen] = np.clip(np.floor(noisy), 0, 255)
        if "shift" in self.kinds and self.pad:
            n = self.pad
            padded = np.pad(out, ((0, 0), (0, 0), (n, n), (n, n)), mode="edge")
            dy, dx = rng.integers(0, 2 * n + 1, (2, b))
            for i in range(b):
                out[i] = padded[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w]
        return out


def fit_student(policy: Any, optimizer: Any, data: Dataset, updates: int, batch_size: int,
                discrete: bool, rng: np.random.Generator, probe: Any = None,
                state_loss: float = 0.0, augment: CaptureAugment | None = None,
                stop: Callable[[], bool] | None = None) -> list[float]:
    """``updates`` Adam steps on minibatches drawn from the whole dataset; their imitation
    losses. With a ``probe`` (a module on the features) and ``state_loss`` > 0 the features
    also regress the standardised true state (see `DistillConfig.state_loss`); with
    ``augment`` each minibatch is augmented first (`CaptureAugment`). `RoundInterrupted`
    when ``stop()`` turns true."""
    import torch

    policy.set_training_mode(True)
    mean, std = (torch.from_numpy(x) for x in data.state_scale())
    losses = []
    for _ in range(updates):
        if stop is not None and stop():
            policy.set_training_mode(False)
            raise RoundInterrupted
        idx = rng.integers(0, data.size, min(batch_size, data.size))
        batch = data.obs[idx] if augment is None else augment(data.obs[idx], rng)
        obs = torch.from_numpy(batch).float()  # the policy divides by 255
        targets = torch.from_numpy(data.targets[idx])
        states = (torch.from_numpy(data.states[idx]) - mean) / std
        imitation, loss = imitation_and_state_loss(policy, probe, obs, targets, states,
                                                   discrete, state_loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(imitation.item())
    policy.set_training_mode(False)
    return losses


def distill(cfg: TrainConfig, dcfg: DistillConfig, force: bool = True,
            resume: bool = False) -> DistillResult:
    """Train the teacher, distil it into the pixel student with DAgger, optionally fine-tune
    with RL, and save the student as ``pinfactory train`` saves a run (plus the teacher,
    `save_teacher`, written as soon as it exists).

    As a plain run: ``cfg.eval_every`` evaluates the student on unseen seeds after the rounds
    that reach each multiple of it (in labelled steps) and at the end, keeping the best in
    OUT/best; ``cfg.checkpoint_every`` saves the student in OUT/checkpoints/step_N and the
    resumable state (`trainer.lab.distillation.distill_state`) in OUT; Ctrl-C during the
    rounds drops the round under way, saves the run and that state, and raises
    `trainer.library.training.TrainingInterrupted`. ``resume`` continues the run in
    ``cfg.out`` from that state (its teacher, student, optimizer, dataset and generators;
    fresh episodes), redoing the interrupted round. Fine-tuning is not resumable.
    """
    import shutil

    import torch
    from stable_baselines3.common.env_util import make_vec_env

    from trainer.lab.distillation import distill_state
    from trainer.library.pixel_envs import make_pixel_env
    from trainer.library.progress import ProgressBar, training_progress
    from trainer.library.training import (
        BEST,
        CHECKPOINTS,
        RunResult,
        TrainingInterrupted,
        evaluate,
        graceful_sigint,
        note_evaluation,
        results_record,
    )

    dcfg.validate(cfg)
    # the run records the preprocess the student trains on (train.json's filter and crop are
    # what `eval` and `--resume` read), whatever the caller's TrainConfig said
    cfg = replace(cfg, filter=dcfg.filter, crop=dcfg.crop)
    out = Path(cfg.out)
    if resume:
        if not distill_state.has_distill_state(out):
            raise ValueError(f"--resume {out}: no {distill_state.FOLDER}/ to continue from (a "
                             "--teacher state run keeps one when interrupted or with "
                             "--checkpoint-every; a completed run has none)")
        saved = load_teacher(cfg.task, out / teacher_file(cfg.task), 1, cfg.seed)
    else:
        # a saved teacher is checked before anything is written
        saved = None if dcfg.teacher_file is None else load_teacher(
            cfg.task, dcfg.teacher_file, max(dcfg.eval_episodes, 1), cfg.seed,
            dcfg.trust_pickle)
        check_out_dir(cfg.out, force)
        for name in (CHECKPOINTS, BEST, distill_state.FOLDER):
            shutil.rmtree(out / name, ignore_errors=True)
    torch.set_num_threads(cfg.threads)  # the train config's key
    writer = _tensorboard(out, cfg.tensorboard)
    teacher, teacher_score, teacher_steps = saved or train_teacher(
        cfg.task, dcfg.teacher_steps, cfg.seed, out / "tb" if cfg.tensorboard else None,
        cfg.progress, max(dcfg.eval_episodes, 1))
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
        save_teacher(teacher, out / teacher_file(cfg.task))
    pre = dcfg.preprocess(cfg.task)
    student = build_model(cfg, make_vec_env(lambda: make_pixel_env(cfg.task, preprocess=pre),
                                            n_envs=cfg.n_envs, seed=cfg.seed))
    policy = student.policy
    discrete = hasattr(student.action_space, "n")
    augment = None if dcfg.augment is None else CaptureAugment.parse(dcfg.augment)
    per_round = cfg.steps // dcfg.rounds
    updates = max(1, round(dcfg.epochs * per_round / dcfg.batch_size))
    target_shape = (student.action_space.n,) if discrete else student.action_space.shape
    rng = np.random.default_rng(cfg.seed)
    history: list[RoundStats] = []
    start, wall_before, best = 0, 0.0, None
    rollout_rng = None

    def fitting(state_size: int) -> tuple[Any, Any, Dataset]:
        """The state probe (it regresses the state from the features in training only: not
        part of the run's policy, though a resumable state keeps it), the optimizer and the
        dataset."""
        probe = torch.nn.Linear(policy.features_dim, state_size)
        optimizer = torch.optim.Adam([*policy.parameters(), *probe.parameters()],
                                     lr=cfg.learning_rate or dcfg.learning_rate)
        return probe, optimizer, Dataset(per_round * dcfg.rounds,
                                         student.observation_space.shape, target_shape,
                                         state_size)

    if resume:  # what the state is loaded into
        probe, optimizer, data = fitting(STATE_TEACHERS[cfg.task].state_size())
        state = distill_state.load_distill_state(out, student, optimizer, probe, data)
        start, wall_before, best = state.rounds_done, state.wall_time_s, state.best
        history = [RoundStats(**r) for r in state.history]
        teacher_score, teacher_steps = state.teacher_return, state.teacher_steps
        rng.bit_generator.state = state.fit_rng
        rollout_rng = state.rollout_rng
        if start >= dcfg.rounds:
            raise ValueError(f"--resume {out}: its {dcfg.rounds} rounds are done already")
    # a resumed run plays fresh episodes, as a resumed RL run does
    rollout = DaggerRollout(cfg.task, dcfg.n_envs, cfg.seed + start * per_round,
                            dcfg.soft_targets, pre, augment)
    if rollout_rng is not None:
        rollout.rng.bit_generator.state = rollout_rng
    if not resume:  # after the rollout, as before resuming existed (the same draws)
        probe, optimizer, data = fitting(len(rollout.state(rollout.envs[0].unwrapped)))
    log.info("distilling into %s + %s: %d rounds of %d labelled pixel steps, %d updates "
             "each%s", cfg.algo.upper(), cfg.encoder, dcfg.rounds, per_round, updates,
             f", resumed after round {start - 1}" if start else "")
    bar = ProgressBar(dcfg.rounds - start, "DAgger", "round", enabled=cfg.progress)
    run: dict[str, Any] = {"t0": time.monotonic(), "wall_before": wall_before, "best": best,
                           "last_eval": None, "checkpoints": []}
    stop = StopRequest()
    # the generators and dataset size as the round under way found them: an interrupted
    # round is dropped and done again on resume
    at_round: dict[str, Any] = {}

    def snapshot() -> None:
        at_round.update(size=data.size, fit=rng.bit_generator.state,
                        rollout=rollout.rng.bit_generator.state)

    def state_now() -> distill_state.DistillState:
        return distill_state.DistillState(
            len(history), [asdict(r) for r in history], teacher_score, teacher_steps,
            at_round["fit"], at_round["rollout"],
            run["wall_before"] + time.monotonic() - run["t0"], run["best"])

    def record(final_eval: Any = None, student_return: float | None = None) -> dict[str, Any]:
        """train.json's entries beside the config; complete once `student_return` is given."""
        last = history[-1].student_return if history else float("nan")
        result = DistillResult(student, teacher, out, teacher_score, teacher_steps,
                               last if student_return is None else student_return, history)
        progress = RunResult(student, out, data.size, state_now().wall_time_s, 0,
                             student_return is None, final_eval, run["best"],
                             run["checkpoints"])
        return {"distill": {**asdict(dcfg), "dagger_rounds": dcfg.rounds, **result.summary()},
                **results_record(progress)}

    marks = {"eval": (start * per_round // cfg.eval_every + 1) * cfg.eval_every
             if cfg.eval_every else 0,
             "checkpoint": (start * per_round // cfg.checkpoint_every + 1)
             * cfg.checkpoint_every if cfg.checkpoint_every else 0}

    def crossed(name: str, every: int) -> bool:
        if not every or data.size < marks[name]:
            return False
        while marks[name] <= data.size:
            marks[name] += every
        return True

    class PixelStudent(ImitationStudent):  # this student's part of the one imitation loop
        def collect(self, index: int, beta: float) -> int:
            snapshot()
            data.add(*rollout.collect(per_round, beta, teacher, student, stop))
            return per_round

        def fit(self, index: int) -> list[float]:
            return fit_student(policy, optimizer, data, updates, dcfg.batch_size, discrete, rng,
                               probe, dcfg.state_loss, augment, stop)

        def report(self, done: ImitationRound, started: float) -> None:
            i, losses = done.index, done.losses
            tenth = max(1, len(losses) // 10)
            s_ret = _mean(student_returns(student, cfg.task, dcfg.eval_episodes, cfg.seed + i,
                                          pre))
            t_ret = _mean(teacher_returns(teacher, cfg.task, dcfg.eval_episodes, cfg.seed + i))
            stats = RoundStats(i, done.beta, data.size, float(np.mean(losses[:tenth])),
                               float(np.mean(losses[-tenth:])), s_ret, t_ret,
                               time.perf_counter() - started, done.seconds)
            history.append(stats)
            bar.update(1)
            bar.note(loss=f"{stats.loss:.3f}", student=f"{s_ret:.1f}", teacher=f"{t_ret:.1f}")
            log.debug("round %d: beta %.3f, %d samples, loss %.3f, student %.1f, teacher %.1f",
                      i, done.beta, data.size, stats.loss, s_ret, t_ret)
            if writer is not None:
                for name in ("loss", "student_return", "teacher_return", "beta", "samples"):
                    writer.add_scalar(f"distill/{name}", getattr(stats, name), i)
            student.num_timesteps = data.size  # the steps of a checkpoint or the best's
            if crossed("eval", cfg.eval_every):
                result = evaluate(student, cfg.task, cfg.eval_episodes, preprocess=pre)
                note_evaluation(student, cfg, run, result)
            if crossed("checkpoint", cfg.checkpoint_every):
                from trainer.library.run_files import save_policy

                snapshot()  # the state after this round
                checkpoint = out / CHECKPOINTS / f"step_{data.size}"
                save_policy(student, checkpoint / "model")
                run["checkpoints"].append(checkpoint)
                distill_state.save_distill_state(out, state_now(), student, optimizer, probe, data)
                save_run(student, cfg, extra=record(), preprocess=pre)

    try:
        with graceful_sigint(stop):
            imitate(PixelStudent(), dcfg.rounds, dcfg.beta_decay, start=start)
    except RoundInterrupted:
        data.size = at_round["size"]
        student.num_timesteps = data.size
        distill_state.save_distill_state(out, state_now(), student, optimizer, probe, data)
        save_run(student, cfg, extra=record(), preprocess=pre)
        raise TrainingInterrupted(RunResult(student, out, data.size, state_now().wall_time_s,
                                            start * per_round, True, None, run["best"],
                                            run["checkpoints"])) from None
    finally:
        bar.close()
        rollout.close()
    if dcfg.finetune_steps:
        log.info("fine-tuning the student with %s for %d steps", cfg.algo.upper(),
                 dcfg.finetune_steps)
        student.learn(dcfg.finetune_steps, tb_log_name="finetune",
                      callback=training_progress(dcfg.finetune_steps, "fine-tuning")
                      if cfg.progress else None)
    final = _mean(student_returns(student, cfg.task, dcfg.eval_episodes, cfg.seed + dcfg.rounds,
                                  pre)) if dcfg.finetune_steps else history[-1].student_return
    final_eval = None
    if cfg.eval_every:
        last = run["last_eval"]
        if last is not None and last[0] == student.num_timesteps and not dcfg.finetune_steps:
            evaluation = last[1]
        else:
            evaluation = evaluate(student, cfg.task, cfg.eval_episodes, preprocess=pre)
            note_evaluation(student, cfg, run, evaluation)
        final_eval = evaluation.to_dict()
    if writer is not None:
        writer.close()
    snapshot()
    save_run(student, cfg, extra=record(final_eval, final), preprocess=pre)
    distill_state.remove_distill_state(out)  # complete: nothing to resume
    return DistillResult(student, teacher, out, teacher_score, teacher_steps, final, history,
                         start * per_round, final_eval, run["best"], run["checkpoints"])


def save_teacher(teacher: Any, path: Path) -> None:
    """Save a teacher at ``path``: a linear or planner one as its JSON; an SB3 one as
    ``teacher.json`` + ``teacher.safetensors`` (what `load_teacher` reads) and, when trained
    here, SB3's ``teacher.zip`` for SB3's own tools."""
    if not hasattr(teacher, "policy"):
        teacher.save(path)
        return
    from trainer.library.run_files import save_policy

    if hasattr(teacher, "save"):
        teacher.save(path)
    save_policy(teacher, path)


def teacher_file(task: str) -> str:
    """Where a run keeps its teacher: ``teacher.zip`` (SB3; its policy in ``teacher.json`` +
    ``teacher.safetensors`` beside it) or ``teacher.json`` (linear gains, or which planner)."""
    return "teacher.zip" if STATE_TEACHERS[task].algo not in ("linear", "planner") \
        else "teacher.json"


def summary_line(result: DistillResult, cfg: TrainConfig, dcfg: DistillConfig) -> str:
    """Student beside teacher, random play and the task's maximum."""
    from trainer.library.training import format_return, return_scale

    samples = result.rounds[-1].samples if result.rounds else 0
    return (f"student return {format_return(result.student_return)}, teacher "
            f"{format_return(result.teacher_return)} (deterministic, mean of "
            f"{dcfg.eval_episodes} evaluation episodes; {return_scale(cfg.task)}); "
            f"{samples:,} labelled pixel steps at {result.steps_per_s:,.0f} steps/s "
            f"(collecting and fitting, evaluation excluded)")


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def _tensorboard(out: Path, enabled: bool) -> Any:
    if not enabled:
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb" / "distill"))
