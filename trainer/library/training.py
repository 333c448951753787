"""Train a pixel policy with Stable-Baselines3 and save what the device and server need."""

from __future__ import annotations

import json
import logging
import shutil
import signal
import threading
import time
from abc import abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from device.schema import Int, setting
from shaders.encoder_file import EncoderFile

log = logging.getLogger(__name__)

ALGORITHMS = ("ppo", "a2c", "dqn", "sac", "ddpg", "td3")
ON_POLICY = ("ppo", "a2c")
# the action spaces each algorithm handles (SB3 asserts on any other)
ACTION_SPACES = {"ppo": ("discrete", "continuous"), "a2c": ("discrete", "continuous"),
                 "dqn": ("discrete",), "sac": ("continuous",), "ddpg": ("continuous",),
                 "td3": ("continuous",)}
# each pixel task's action space, as (kind, gymnasium space class)
TASK_ACTIONS = {"cartpole": ("discrete", "Discrete"), "pendulum": ("continuous", "Box"),
                "minigrid-empty": ("discrete", "Discrete"),
                "minigrid-doorkey": ("discrete", "Discrete"),
                "walker2d": ("continuous", "Box"), "hopper": ("continuous", "Box")}
# the best return an episode can score: CartPole's time limit, Pendulum's zero cost, MiniGrid's
# goal reward 1 - 0.9 * steps / max_steps (below 1 by a little)
MAX_RETURN = {"cartpole": 500.0, "pendulum": 0.0, "minigrid-empty": 1.0,
              "minigrid-doorkey": 1.0}

# the first evaluation seed of train runs and distilled students, far from the training seeds
# (so an evaluation plays episodes training never saw)
EVAL_SEED = 1_000_000
# a run's periodic checkpoints: OUT/checkpoints/step_<N>/ (model.json + model.safetensors and
# train_state.json + train_state.safetensors); the best evaluated policy: OUT/best/, a whole run
CHECKPOINTS = "checkpoints"
BEST = "best"
# what `--resume` needs beyond the policy: the optimizers' state (safetensors) and the counters
# (JSON) of SB3's algorithm, beside a policy's model.json; written last, so it marks a whole save
STATE = "train_state"
TRAINED_POLICY = f"{STATE}_policy.safetensors"  # a ModelRecipe's trained policy, beside it
STATE_FORMAT = "pinfactory-train-state"
STATE_VERSION = 1
MAX_STATE_BYTES = 16 << 20
# the keys a resumed run may change: how long it trains and how it is watched, not what it trains
RUN_CONTROL = ("steps", "out", "progress", "tensorboard", "eval_every", "eval_episodes",
               "checkpoint_every", "threads")


@dataclass
class TrainConfig:
    """Everything one training run needs; the CLI fills it from flags or a TOML file."""

    algo: str = "ppo"
    task: str = "cartpole"
    encoder: str = "miniconv-4"
    steps: int = 20_000
    seed: int = 0
    out: str = "runs/train"
    features_dim: int = 256
    n_envs: int = 4
    buffer_size: int = 20_000
    learning_rate: float | None = None
    progress: bool = True
    tensorboard: bool = True
    filter: str = "nearest"
    crop: bool = False
    first_conv: str = "auto"
    eval_every: int = setting(0, Int(0), "evaluate the policy every this many steps (0: never) "
                                         "on eval_episodes unseen seeds, keeping the best in "
                                         "OUT/best; and once more at the end (--teacher "
                                         "state: labelled steps, after the rounds that reach "
                                         "each multiple)")
    eval_episodes: int = setting(10, Int(1, 10_000), "episodes per evaluation")
    checkpoint_every: int = setting(0, Int(0), "save a checkpoint every this many steps in "
                                               "OUT/checkpoints/step_N (0: only the end's and "
                                               "an interrupted run's, in OUT); "
                                               "`--resume OUT` continues from the latest "
                                               "(--teacher state: labelled steps; the "
                                               "resumable state is OUT/distill_state)")
    threads: int = setting(1, Int(1, 256), "torch threads for the update (1 is fastest on a "
                                           "small shared machine, docs/benchmarks.md; more "
                                           "may sum floats in another order)")

    def preprocess(self) -> Any:
        """The `shaders.preprocess.Preprocess` (filter, task crop) the frames go through."""
        from trainer.library.pixel_envs import task_preprocess

        return task_preprocess(self.task, self.filter, self.crop)

    def validate(self) -> None:
        from trainer.library.encoder_tuning import check_first_conv
        from trainer.library.extractor import ENCODERS
        from trainer.library.task_names import pixel_task

        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo = {self.algo!r}: must be one of {', '.join(ALGORITHMS)}")
        self.task = pixel_task(self.task, "task")  # a Gymnasium id or another table's name too
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder = {self.encoder!r}: must be one of {', '.join(ENCODERS)}")
        check_first_conv(self.first_conv)
        for name in ("steps", "n_envs", "buffer_size", "features_dim", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)}: must be >= 1")
        for name in ("eval_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be >= 0 (0: off)")
        self.preprocess()  # a bad filter, or a crop for a task without a window, in one line
        kind, space = TASK_ACTIONS[self.task]
        if kind not in ACTION_SPACES[self.algo]:
            fits = [a for a in ALGORITHMS if kind in ACTION_SPACES[a]]
            fits = sorted(fits, key=lambda a: a in ON_POLICY)  # the specialists first
            raise ValueError(f"{self.algo} needs a {ACTION_SPACES[self.algo][0]} action space; "
                             f"{self.task}'s is {kind} ({space}); use "
                             f"{', '.join(fits[:-1])} or {fits[-1]}")


def algo_class(algo: str) -> Any:
    """The SB3 algorithm class for one of `ALGORITHMS`."""
    import stable_baselines3 as sb3

    return {"ppo": sb3.PPO, "a2c": sb3.A2C, "dqn": sb3.DQN, "sac": sb3.SAC,
            "ddpg": sb3.DDPG, "td3": sb3.TD3}[algo]


def build_model(cfg: TrainConfig, env: Any = None) -> Any:
    """An SB3 model for `cfg` on its pixel task (a vectorised env is made when not given)."""
    from stable_baselines3.common.env_util import make_vec_env

    from trainer.library.pixel_envs import make_pixel_env

    cfg.validate()
    if env is None:
        preprocess = cfg.preprocess()
        env = make_vec_env(lambda: make_pixel_env(cfg.task, preprocess=preprocess),
                           n_envs=cfg.n_envs if cfg.algo in ON_POLICY else 1, seed=cfg.seed)
    from trainer.library.sb3_logs import without_stray_logs

    return without_stray_logs(algo_class(cfg.algo)("CnnPolicy", env, **model_kwargs(cfg, env)))


def model_kwargs(cfg: TrainConfig, env: Any) -> dict[str, Any]:
    """The SB3 constructor arguments (policy kwargs, hyperparameters) of `cfg` on `env`."""
    import numpy as np
    from stable_baselines3.common.noise import NormalActionNoise

    from trainer.library.extractor import policy_kwargs_for

    on_policy = cfg.algo in ON_POLICY
    kwargs: dict[str, Any] = dict(
        policy_kwargs=policy_kwargs_for(cfg.encoder, cfg.features_dim, cfg.first_conv),
        seed=cfg.seed, verbose=0,
        tensorboard_log=str(Path(cfg.out) / "tb") if cfg.tensorboard else None,
    )
    if cfg.learning_rate is not None:
        kwargs["learning_rate"] = cfg.learning_rate
    if cfg.algo == "ppo":
        kwargs.update(n_steps=128, batch_size=128, n_epochs=4, ent_coef=0.01)
    elif not on_policy:
        kwargs.update(buffer_size=cfg.buffer_size, learning_starts=min(1000, cfg.steps // 10),
                      optimize_memory_usage=True,
                      replay_buffer_kwargs=dict(handle_timeout_termination=False))
        if cfg.algo in ("ddpg", "td3"):
            n = env.action_space.shape[0]
            kwargs["action_noise"] = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
        if cfg.algo == "sac":
            kwargs.update(batch_size=64)
    return kwargs


def find_extractor(model: Any) -> Any:
    """The features extractor the acting network uses (actor for off-policy algorithms)."""
    policy = model.policy
    for owner in (getattr(policy, "actor", None), getattr(policy, "q_net", None), policy):
        if owner is not None and getattr(owner, "features_extractor", None) is not None:
            return owner.features_extractor
    raise ValueError(f"{type(model).__name__}: no features extractor found")


def save_run(model: Any, cfg: TrainConfig, extra: dict[str, Any] | None = None,
             preprocess: Any = None) -> Path:
    """Save the policy (``model.json`` + ``model.safetensors``, what every loader reads; SB3's
    ``model.zip`` beside them for SB3's own tools), ``train.json`` and, for MiniConv, the
    device-facing encoder files.

    `preprocess` (a `shaders.preprocess.Preprocess`) is the filter and crop the run trained on;
    it goes into encoder.json's metadata, whence `export` and `serve` take it."""
    from trainer.library.extractor import MiniConvExtractor
    from trainer.library.run_files import save_policy

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "model.zip")
    save_policy(model, out / "model.zip")
    (out / "train.json").write_text(json.dumps({**asdict(cfg), **(extra or {})}, indent=2) + "\n")
    extractor = find_extractor(model)
    if isinstance(extractor, MiniConvExtractor):
        head = {k: v.detach().cpu().numpy() for k, v in extractor.head.state_dict().items()}
        EncoderFile(extractor.spec, extractor.encoder.export_weights(), head,
                    metadata={"algo": cfg.algo, "task": cfg.task, "seed": cfg.seed,
                              "steps": cfg.steps, "features_dim": cfg.features_dim,
                              **({} if preprocess is None
                                 else {"preprocess": preprocess.to_dict()})}).save(out)
    return out


def check_out_dir(out: str | Path, force: bool = False) -> None:
    """Refuse an output directory that holds files already, unless ``force``; an interrupted
    run is refused with the ``--resume`` that continues it."""
    from device.options import refuse_earlier_output

    record = read_record(out)
    if not force and record is not None and not record.get("complete", True):
        raise FileExistsError(f"--out {out}: holds an interrupted run "
                              f"({record.get('steps_done', 0)} of {record.get('steps')} steps); "
                              f"continue it with --resume {out}, or give --force to start over")
    refuse_earlier_output(out, force, "run")


def read_record(run: str | Path) -> dict[str, Any] | None:
    """A run directory's train.json, or None where it has none (or not a JSON table)."""
    path = Path(run) / "train.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


# --------------------------------------------------------------------------- evaluation


@dataclass
class EvalResult:
    """Returns of deterministic episodes on seeds ``seed``, ``seed + 1``, ..."""

    returns: list[float]
    seed: int

    @property
    def mean(self) -> float:
        return float(sum(self.returns) / len(self.returns))

    @property
    def std(self) -> float:  # the population's: these are all the episodes there are
        m = self.mean
        return float((sum((r - m) ** 2 for r in self.returns) / len(self.returns)) ** 0.5)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "std": self.std, "min": min(self.returns),
                "max": max(self.returns), "episodes": len(self.returns), "seed": self.seed}

    def line(self) -> str:
        """"23.4 ± 5.1 (min 12.0, max 40.0) over 10 episodes, seeds 1000000..1000009"."""
        last = self.seed + len(self.returns) - 1
        return (f"{format_return(self.mean)} ± {format_return(self.std)} (min "
                f"{format_return(min(self.returns))}, max {format_return(max(self.returns))}) "
                f"over {len(self.returns)} episode{'s' if len(self.returns) != 1 else ''}, "
                f"seed{'s' if last > self.seed else ''} {self.seed}"
                f"{f'..{last}' if last > self.seed else ''}")


def eval_seed() -> int:
    """The first evaluation seed of train runs (`EVAL_SEED`)."""
    return EVAL_SEED


def evaluate(policy: Any, task: str, episodes: int, seed: int | None = None,
             preprocess: Any = None, env: Any = None, frames: list | None = None,
             stop: Callable[[], bool] | None = None) -> EvalResult | None:
    """Deterministic returns of ``policy`` (an SB3 model or a `SavedPolicy`) on the pixel
    task, episode ``i`` on seed ``seed + i`` (default `eval_seed`). ``frames`` collects the
    first episode's newest 84x84 RGB frame at each step, as the policy got it; ``stop``,
    polled every step, abandons the evaluation (None is returned)."""
    import numpy as np

    from trainer.library.pixel_envs import make_pixel_env

    base = eval_seed() if seed is None else seed
    own = env is None
    if own:
        env = make_pixel_env(task, preprocess=preprocess)
    returns: list[float] = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=base + i)
            keep = frames is not None and i == 0
            if keep:
                frames.append(obs[..., -3:].copy())
            total, done = 0.0, False
            while not done:
                if stop is not None and stop():
                    return None
                action, _ = policy.predict(obs, deterministic=True)
                action = int(action) if np.ndim(action) == 0 else np.asarray(action, np.float32)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
                if keep:
                    frames.append(obs[..., -3:].copy())
            returns.append(total)
    finally:
        if own:
            env.close()
    return EvalResult(returns, base)


# ------------------------------------------------------------------ checkpoints and resuming


def save_train_state(model: Any, directory: str | Path, extra: dict[str, Any],
                     with_policy: bool = False) -> Path:
    """Write what resuming needs beside the policy at ``directory``: every optimizer's state and
    SB3's other tensors (``train_state.safetensors``), the step and episode counters, the last
    episodes' returns and ``extra`` (``train_state.json``, written last). No pickle.

    ``with_policy``: the trained policy's weights go into ``train_state_policy.safetensors``
    too, for a run whose saved policy is not the model it trains (a `ModelRecipe`'s deployed
    model)."""
    from safetensors.torch import save_file, save_model
    from stable_baselines3.common.save_util import recursive_getattr

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, Any] = {}
    optimizers: dict[str, Any] = {}
    names, variables = model._get_torch_save_params()
    for name in names:
        if name != "policy":  # the policy's weights are model.safetensors
            optimizers[name] = optimizer_layout(recursive_getattr(model, name), name, tensors)
    for name in variables:
        tensors[f"var/{name}"] = recursive_getattr(model, name).detach().cpu().contiguous()
    save_file(tensors, str(d / f"{STATE}.safetensors"))
    if with_policy:  # save_model: modules shared by two names (SB3's extractors) stored once
        save_model(model.policy, str(d / TRAINED_POLICY))
    episodes = [{k: float(v) for k, v in info.items() if k in ("r", "l", "t")}
                for info in list(model.ep_info_buffer or [])]
    doc = {"format": STATE_FORMAT, "version": STATE_VERSION, "algorithm": type(model).__name__,
           "num_timesteps": int(model.num_timesteps), "episode_num": int(model._episode_num),
           "episodes": episodes, "optimizers": optimizers, "variables": list(variables),
           "policy_in_state": with_policy, **extra}
    path = d / f"{STATE}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def optimizer_layout(optimizer: Any, name: str, tensors: dict[str, Any]) -> dict[str, Any]:
    """A torch optimizer's state as JSON-able data, its tensors added to ``tensors`` under
    ``NAME/INDEX/KEY`` (for one safetensors file; no pickle)."""
    import torch

    sd = optimizer.state_dict()
    state: dict[str, dict[str, Any]] = {}
    for idx, entry in sd["state"].items():
        state[str(idx)] = {}
        for k, v in entry.items():
            if torch.is_tensor(v):
                key = f"{name}/{idx}/{k}"
                tensors[key] = v.detach().cpu().contiguous()
                state[str(idx)][k] = {"__tensor__": key}
            else:
                state[str(idx)][k] = v
    return {"state": state, "param_groups": sd["param_groups"]}


def load_optimizer_layout(optimizer: Any, layout: dict[str, Any],
                          tensor: Callable[[str], Any], where: str) -> None:
    """Load `optimizer_layout`'s data into ``optimizer``; ``tensor(key)`` gives its tensors. A
    layout that does not fit is one ValueError naming ``where``."""
    try:
        state = {int(idx): {k: tensor(v["__tensor__"]) if isinstance(v, dict) else v
                            for k, v in entry.items()}
                 for idx, entry in layout["state"].items()}
        optimizer.load_state_dict({"state": state, "param_groups": layout["param_groups"]})
    except (KeyError, TypeError, RuntimeError) as exc:
        raise ValueError(f"{where}: the optimizer state does not fit ({exc})") from None


def read_train_state(directory: str | Path) -> dict[str, Any]:
    """``train_state.json`` of a checkpoint, checked; one ValueError line otherwise."""
    from trainer.library.run_files import read_format_json

    path = Path(directory) / f"{STATE}.json"
    doc = read_format_json(path, STATE_FORMAT, STATE_VERSION, "a training state file",
                           MAX_STATE_BYTES)
    if not isinstance(doc.get("num_timesteps"), int):
        raise ValueError(f"{path}: needs num_timesteps")
    return doc


def latest_checkpoint(run: str | Path) -> Path | None:
    """The save of ``run`` with the most steps that `--resume` can continue from: the run's
    own files (its end, or where it was interrupted) or one of OUT/checkpoints/step_N."""
    from trainer.library.run_files import has_policy

    run = Path(run)
    found, most = None, -1
    for d in [run, *sorted((run / CHECKPOINTS).glob("step_*"))]:
        if not ((d / f"{STATE}.json").is_file() and has_policy(d)):
            continue
        steps = read_train_state(d)["num_timesteps"]
        if steps > most:
            found, most = d, steps
    return found


def load_train_state(model: Any, directory: str | Path) -> dict[str, Any]:
    """Load a checkpoint (the policy's safetensors, `save_train_state`'s files) into ``model``,
    an SB3 algorithm built with the run's config; returns train_state.json's contents."""
    from collections import deque

    from safetensors.torch import load_file, load_model
    from stable_baselines3.common.save_util import recursive_getattr

    from trainer.library.run_files import load_weights

    d = Path(directory)
    doc = read_train_state(d)
    if doc.get("algorithm") not in (None, type(model).__name__):
        raise ValueError(f"{d}: a {doc['algorithm']} checkpoint, the run is "
                         f"{type(model).__name__}")
    weights = d / f"{STATE}.safetensors"
    tensors = load_file(str(weights)) if weights.is_file() else {}
    names, variables = model._get_torch_save_params()

    def tensor(key: Any) -> Any:
        if key not in tensors:
            raise ValueError(f"{weights}: no tensor {key!r}")
        return tensors[key]

    if doc.get("policy_in_state"):
        try:
            load_model(model.policy, str(d / TRAINED_POLICY))
        except (OSError, RuntimeError) as exc:
            raise ValueError(f"{d / TRAINED_POLICY}: not the trained policy of this "
                             f"{type(model.policy).__name__} ({exc})") from None
    else:
        load_weights(model.policy, d / "model")

    for name, layout in (doc.get("optimizers") or {}).items():
        if name not in names or name == "policy":
            raise ValueError(f"{d}: {type(model).__name__} has no optimizer {name!r}")
        load_optimizer_layout(recursive_getattr(model, name), layout, tensor, f"{d}: {name}")
    for name in doc.get("variables") or []:
        if name not in variables:
            raise ValueError(f"{d}: {type(model).__name__} has no variable {name!r}")
        recursive_getattr(model, name).data.copy_(tensor(f"var/{name}"))
    model.num_timesteps = doc["num_timesteps"]
    model._episode_num = int(doc.get("episode_num", 0))
    model.ep_info_buffer = deque(doc.get("episodes") or [], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    return doc


def resume_config(run: str | Path, given: dict[str, Any]) -> TrainConfig:
    """The config a resumed run continues with: its train.json's, with ``given`` (the flags and
    --config keys the user gave) allowed to change only `RUN_CONTROL`; any other difference is
    one line. ``steps`` stays the total (the run's own unless given)."""
    run = Path(run)
    record = read_record(run)
    if record is None:
        if not run.is_dir():
            raise FileNotFoundError(f"--resume {run}: no such run directory")
        raise FileNotFoundError(f"--resume {run}: no train.json; not a pinfactory train run")
    names = [f.name for f in fields(TrainConfig)]
    stored = TrainConfig(**{k: record[k] for k in names if k in record})
    stored.validate()
    given = {k: v for k, v in given.items() if k != "out" or Path(v) != run}
    wanted = replace(stored, **given)
    wanted.validate()  # names normalised (CartPole-v1 is cartpole) before comparing
    differ = [f"{k} = {getattr(wanted, k)!r} (the run's: {getattr(stored, k)!r})"
              for k in names if k in given and k not in RUN_CONTROL
              and getattr(wanted, k) != getattr(stored, k)]
    if "out" in given:
        differ.insert(0, f"out = {given['out']!r} (a resumed run stays in {str(run)!r})")
    if differ:
        raise ValueError(f"--resume {run}: {'; '.join(differ)}: a resumed run keeps its "
                         f"config; leave {'that' if len(differ) == 1 else 'those'} out, or "
                         f"train a new --out")
    wanted.out = str(run)
    return wanted


# ------------------------------------------------------------------------------ training


@dataclass
class RunResult:
    """What `run_training` did: the run's policy (a `ModelRecipe`'s deployed model), where it
    is, how far it got and its evaluations (each `EvalResult.to_dict`; ``best`` also names its
    ``step``)."""

    model: Any
    out: Path
    steps_done: int
    wall_time_s: float
    resumed_from: int = 0
    interrupted: bool = False
    final_eval: dict[str, Any] | None = None
    best: dict[str, Any] | None = None
    checkpoints: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class ModelRecipe:
    """A model `run_training` trains in place of `build_model`'s plain pixel model.

    `build` makes the SB3 model that is trained; `deployed` gives the plain pixel model that
    carries its actor: the one every evaluation plays and every save writes as the run's policy
    (``model.*``, the encoder files), while the trained model's whole policy goes into
    ``train_state.safetensors`` so that `--resume` continues it. `record` names the recipe in
    train.json (``{"critic": "state"}``)."""

    build: Callable[[TrainConfig], Any]
    deployed: Callable[[Any, TrainConfig], Any]
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def policy_in_state(self) -> bool:
        return self is not PLAIN


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a run, after it saved what it had (`result`): `--resume` continues it."""

    def __init__(self, result: RunResult) -> None:
        super().__init__(f"interrupted at {result.steps_done} steps; saved in {result.out}")
        self.result = result


class StopRequest:
    """Set by the first Ctrl-C; the callbacks end training at the next step."""

    requested = False

    def __call__(self) -> bool:
        return self.requested


@contextmanager
def graceful_sigint(stop: StopRequest) -> Iterator[None]:
    """The first SIGINT sets ``stop`` (training ends at its next step and saves); a second
    raises KeyboardInterrupt at once. Only in the main thread (where signals are handled)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _callbacks(cfg: TrainConfig, run: dict[str, Any], stop: StopRequest,
               recipe: ModelRecipe) -> list[Any]:
    """SB3 callbacks: stop on Ctrl-C; checkpoints every ``checkpoint_every`` steps; an
    evaluation every ``eval_every`` steps, the best policy saved as a whole run in OUT/best."""
    from stable_baselines3.common.callbacks import BaseCallback

    class StopOnRequest(BaseCallback):
        def _on_step(self) -> bool:
            return not stop.requested

    class Every(BaseCallback):
        every = 0

        def _on_training_start(self) -> None:
            self.next = (self.model.num_timesteps // self.every + 1) * self.every

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next:
                return True
            while self.next <= self.num_timesteps:
                self.next += self.every
            return self.act()

        @abstractmethod
        def act(self) -> bool:
            """What runs every `every` steps; False stops training."""

    class Checkpoints(Every):
        every = cfg.checkpoint_every

        def act(self) -> bool:
            d = Path(cfg.out) / CHECKPOINTS / f"step_{self.num_timesteps}"
            save_checkpoint(self.model, d, run, cfg, recipe)
            run["checkpoints"].append(d)
            return True

    class Evaluations(Every):
        every = cfg.eval_every

        def _on_training_start(self) -> None:
            from trainer.library.pixel_envs import make_pixel_env

            super()._on_training_start()
            self.env = make_pixel_env(cfg.task, preprocess=cfg.preprocess())

        def _on_training_end(self) -> None:
            self.env.close()

        def act(self) -> bool:
            policy = recipe.deployed(self.model, cfg)
            result = evaluate(policy, cfg.task, cfg.eval_episodes, env=self.env, stop=stop)
            if result is None:
                return False
            self.logger.record("eval/mean_return", result.mean)
            self.logger.record("eval/std_return", result.std)
            note_evaluation(policy, cfg, run, result, recipe)
            return True

    out: list[Any] = [StopOnRequest()]
    if cfg.checkpoint_every:
        out.append(Checkpoints())
    if cfg.eval_every:
        out.append(Evaluations())
    return out


def save_checkpoint(model: Any, directory: str | Path, run: dict[str, Any], cfg: TrainConfig,
                    recipe: ModelRecipe | None = None) -> Path:
    """The run's policy (model.json + model.safetensors; `recipe`'s deployed model) and
    `save_train_state` of the trained ``model`` in ``directory``."""
    from trainer.library.run_files import save_policy

    recipe = recipe or PLAIN
    d = Path(directory)
    save_policy(recipe.deployed(model, cfg), d / "model")
    save_train_state(model, d, _state_extra(run), recipe.policy_in_state)
    return d


def _state_extra(run: dict[str, Any]) -> dict[str, Any]:
    return {"wall_time_s": run["wall_before"] + time.monotonic() - run["t0"],
            "best": run["best"]}


def note_evaluation(model: Any, cfg: TrainConfig, run: dict[str, Any],
                    result: EvalResult, recipe: ModelRecipe | None = None) -> None:
    """Log an evaluation of ``model`` (the run's policy, a recipe's deployed model) and keep
    it in OUT/best when it is the best so far."""
    n = int(model.num_timesteps)
    run["last_eval"] = (n, result)
    best = run["best"]
    better = best is None or result.mean > best["mean"]
    log.info("evaluation at step %d: %s%s", n, result.line(), " (best so far)" if better else "")
    if better:
        run["best"] = {**result.to_dict(), "step": n}
        save_run(model, replace(cfg, out=str(Path(cfg.out) / BEST)),
                 extra={**(recipe or PLAIN).record, "best_eval": run["best"], "steps_done": n},
                 preprocess=cfg.preprocess())


def run_training(cfg: TrainConfig, force: bool = False, resume: bool = False,
                 recipe: ModelRecipe | None = None) -> RunResult:
    """Train and save, with the periodic evaluations and checkpoints ``cfg`` asks for; the
    model trained is `build_model`'s, or `recipe`'s (`ModelRecipe`).

    A new run refuses an output directory that holds files already unless ``force`` (which
    also drops its earlier checkpoints and best model). ``resume`` continues the run in
    ``cfg.out`` (see `resume_config`) from its `latest_checkpoint` to ``cfg.steps`` in all: the
    policy and optimizers as saved; the replay buffer of an off-policy algorithm is not kept,
    so it is refilled (``learning_starts`` steps) before training goes on. Ctrl-C ends training
    at its next step, saves the run as it is (its files, resumable) and raises
    `TrainingInterrupted`; train.json says ``"complete": false`` until the run is done.
    """
    import torch

    from trainer.library.run_files import has_policy

    cfg.validate()
    out = Path(cfg.out)
    if not resume:
        check_out_dir(out, force)
    torch.set_num_threads(cfg.threads)
    recipe = recipe or PLAIN
    model = recipe.build(cfg)
    done, wall_before, best = 0, 0.0, None
    if resume:
        found = latest_checkpoint(out)
        if found is not None:
            state = load_train_state(model, found)
            done, wall_before = model.num_timesteps, float(state.get("wall_time_s") or 0.0)
            best = state.get("best")
        elif has_policy(out) and recipe.policy_in_state:
            raise ValueError(f"--resume {out}: no {STATE}.json beside its policy, which holds "
                             "only the deployed actor; this run cannot be continued")
        elif has_policy(out):  # a run saved before checkpoints: its policy, fresh optimizers
            from trainer.library.run_files import load_weights

            load_weights(model.policy, out / "model")
            done = model.num_timesteps = int(
                json.loads((out / "model.json").read_text()).get("num_timesteps", 0))
            log.warning("%s: no %s.json (saved before checkpoints); resuming from its policy "
                        "at step %d with fresh optimizer state", out, STATE, done)
        if done >= cfg.steps:
            raise ValueError(f"--resume {out}: trained for {done} steps already (steps = "
                             f"{cfg.steps}); give a larger --steps to train further")
        if done:
            model.set_random_seed((cfg.seed + done) % 2**32)  # fresh episodes, not the same
            if cfg.algo not in ON_POLICY:  # refill the replay buffer before training on it
                model.learning_starts += done
    elif force:
        for name in (CHECKPOINTS, BEST):
            shutil.rmtree(out / name, ignore_errors=True)
        (out / f"{STATE}.json").unlink(missing_ok=True)
    log.info("training %s with %s on pixel %s for %d steps (seed %d, %s critic)%s",
             cfg.algo.upper(), cfg.encoder, cfg.task, cfg.steps, cfg.seed,
             recipe.record.get("critic", "pixels"), f", resumed at step {done}" if done else "")
    run: dict[str, Any] = {"t0": time.monotonic(), "wall_before": wall_before, "best": best,
                           "last_eval": None, "checkpoints": []}
    out.mkdir(parents=True, exist_ok=True)
    _write_record(cfg, {**recipe.record, "complete": False, "steps_done": done,
                        "wall_time_s": wall_before})
    from stable_baselines3.common.callbacks import CallbackList

    stop = StopRequest()
    with graceful_sigint(stop):
        callbacks = _callbacks(cfg, run, stop, recipe)
        if cfg.progress:
            from trainer.library.progress import training_progress

            callbacks.append(training_progress(cfg.steps - done, f"{cfg.algo.upper()} "
                                               f"{cfg.encoder} on {cfg.task}"))
        model.learn(total_timesteps=cfg.steps - done, tb_log_name=cfg.encoder,
                    reset_num_timesteps=not done, callback=CallbackList(callbacks))
        n = int(model.num_timesteps)
        policy = recipe.deployed(model, cfg)
        final = None
        if cfg.eval_every and not stop.requested:
            last = run["last_eval"]
            if last is not None and last[0] == n:  # the last periodic one was at the end
                final = last[1]
            else:
                final = evaluate(policy, cfg.task, cfg.eval_episodes,
                                 preprocess=cfg.preprocess(), stop=stop)
                if final is not None:
                    note_evaluation(policy, cfg, run, final, recipe)
        complete = n >= cfg.steps
        extra = _state_extra(run)
        result = RunResult(policy, out, n, extra["wall_time_s"], done, not complete,
                           None if final is None else final.to_dict(), run["best"],
                           run["checkpoints"])
        save_run(policy, cfg, extra={**recipe.record, **results_record(result)},
                 preprocess=cfg.preprocess())
        save_train_state(model, out, extra, recipe.policy_in_state)
    if stop.requested and not complete:
        raise TrainingInterrupted(result)
    return result


def results_record(result: RunResult) -> dict[str, Any]:
    """What train.json records of a run beside its config."""
    return {"complete": not result.interrupted, "steps_done": result.steps_done,
            "wall_time_s": round(result.wall_time_s, 3), "final_eval": result.final_eval,
            "best_eval": result.best and {**result.best, "path": BEST}}


def _write_record(cfg: TrainConfig, extra: dict[str, Any]) -> None:
    (Path(cfg.out) / "train.json").write_text(json.dumps({**asdict(cfg), **extra}, indent=2)
                                              + "\n")


PLAIN = ModelRecipe(build_model, lambda model, cfg: model)


def train(cfg: TrainConfig, force: bool = True) -> tuple[Any, Path]:
    """Train and save; returns the model and the output directory.

    With ``force`` False an output directory that holds files already is refused before any
    training (see ``check_out_dir``). A privileged (state) critic is
    `trainer.lab.distillation.privileged_critic.train_with_critic`, which builds on this module;
    evaluations, checkpoints and resuming are `run_training`.
    """
    result = run_training(cfg, force)
    return result.model, result.out


def random_return(task: str, episodes: int = 10, seed: int = 0) -> float:
    """Mean return of uniformly random actions over ``episodes`` seeded episodes of ``task``
    (on the state environment: the return does not depend on how it is observed)."""
    import gymnasium as gym
    import numpy as np

    from trainer.library.pixel_envs import PIXEL_TASKS

    env_id = PIXEL_TASKS[task]
    if env_id.startswith("MiniGrid"):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)
    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def final_returns(model: Any, last: int = 10) -> list[float]:
    """Returns of the last ``last`` training episodes (SB3's Monitor records them)."""
    return [float(info["r"]) for info in list(model.ep_info_buffer or [])[-last:]]


def summary_line(model: Any, cfg: TrainConfig) -> str:
    """The final training return beside random play and the task's maximum."""
    returns = final_returns(model)
    scale = return_scale(cfg.task)
    if not returns:
        return f"no training episode finished in {cfg.steps} steps ({scale})"
    mean = sum(returns) / len(returns)
    return (f"final return {format_return(mean)} (mean of the last {len(returns)} training "
            f"episodes; {scale})")


def return_scale(task: str) -> str:
    """What a return on ``task`` is measured against: random play and the maximum."""
    best = f"max {MAX_RETURN[task]:g}" if task in MAX_RETURN else "no fixed maximum"
    return f"random play ~{format_return(random_return(task))} over 10 seeded episodes, {best}"


def format_return(x: float) -> str:
    """A return for a summary line: three significant digits below 10, one decimal above."""
    return f"{x:.3g}" if abs(x) < 10 else f"{x:.1f}"
