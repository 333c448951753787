"""Train a pixel policy with Stable-Baselines3 and save what the device and server need."""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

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

    def preprocess(self) -> Any:
        """The `shaders.preprocess.Preprocess` (filter, task crop) the frames go through."""
        from trainer.envs import task_preprocess

        return task_preprocess(self.task, self.filter, self.crop)

    def validate(self) -> None:
        from trainer.encoder_tuning import check_first_conv
        from trainer.extractor import ENCODERS
        from trainer.task_names import pixel_task

        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo = {self.algo!r}: must be one of {', '.join(ALGORITHMS)}")
        self.task = pixel_task(self.task, "task")  # a Gymnasium id or another table's name too
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder = {self.encoder!r}: must be one of {', '.join(ENCODERS)}")
        check_first_conv(self.first_conv)
        for name in ("steps", "n_envs", "buffer_size", "features_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)}: must be >= 1")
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

    from trainer.envs import make_pixel_env

    cfg.validate()
    if env is None:
        preprocess = cfg.preprocess()
        env = make_vec_env(lambda: make_pixel_env(cfg.task, preprocess=preprocess),
                           n_envs=cfg.n_envs if cfg.algo in ON_POLICY else 1, seed=cfg.seed)
    return algo_class(cfg.algo)("CnnPolicy", env, **model_kwargs(cfg, env))


def model_kwargs(cfg: TrainConfig, env: Any) -> dict[str, Any]:
    """The SB3 constructor arguments (policy kwargs, hyperparameters) of `cfg` on `env`."""
    import numpy as np
    from stable_baselines3.common.noise import NormalActionNoise

    from trainer.extractor import policy_kwargs_for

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
    from trainer.extractor import MiniConvExtractor
    from trainer.run_files import save_policy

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
    """Refuse an output directory that holds files already, unless ``force``."""
    from device.options import refuse_earlier_output

    refuse_earlier_output(out, force, "run")


def train(cfg: TrainConfig, force: bool = True) -> tuple[Any, Path]:
    """Train and save; returns the model and the output directory.

    With ``force`` False an output directory that holds files already is refused before any
    training (see ``check_out_dir``). A privileged (state) critic is
    `trainer.privileged.train_with_critic`, which builds on this module.
    """
    cfg.validate()
    check_out_dir(cfg.out, force)
    model = build_model(cfg)
    log.info("training %s with %s on pixel %s for %d steps (seed %d, %s critic)",
             cfg.algo.upper(), cfg.encoder, cfg.task, cfg.steps, cfg.seed, "pixels")
    model.learn(total_timesteps=cfg.steps, progress_bar=cfg.progress, tb_log_name=cfg.encoder)
    return model, save_run(model, cfg, preprocess=cfg.preprocess())


def random_return(task: str, episodes: int = 10, seed: int = 0) -> float:
    """Mean return of uniformly random actions over ``episodes`` seeded episodes of ``task``
    (on the state environment: the return does not depend on how it is observed)."""
    import gymnasium as gym
    import numpy as np

    from trainer.envs import PIXEL_TASKS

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
