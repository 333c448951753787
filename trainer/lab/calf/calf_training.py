"""Network-aware training: one regime, one environment, one seed per call.

A regime only chooses the links the training environments run behind (the augmentation is
the environment's, the same in every regime). The thesis's regimes (sections 8.4.2, 8.6.2),
as round-trip figures split over uplink and downlink (``trainer.library.net.presets``):

- ``baseline``: no network; ``delay-only`` / ``latency-only``: constant 50 ms;
  ``stochastic``: max(0, N(0, 40^2)) ms; ``loss-only``: 10% loss, no delay.
- ``full``: the whole network model (latency, jitter and loss). Where the thesis fits it to
  Wi-Fi-normal, here the vectorised environments cycle through the environment's mixture of
  links (``EnvSpec.full_mixture``), so one policy covers the range it is deployed on:
  CartPole's is half Wi-Fi-degraded and a quarter each Wi-Fi-normal and Ethernet-clean;
  DoorKey's swaps Ethernet-clean for no network at all (``no-network``), because at its
  50 ms period Ethernet-clean and Wi-Fi-normal both deliver one period late each way, and
  without a link on time the policy fails in Sim-Clean.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trainer.lab.calf.calf_envs import FULL_MIXTURE, EnvSpec, env_spec, make_env
from trainer.lab.calf.virtual_clock import schedule_ticks
from trainer.library.net.models import EdgeModel
from trainer.library.net.names import REGIMES
from trainer.library.net.presets import preset, regime
from trainer.library.sb3_logs import without_stray_logs

NO_NETWORK = "no-network"  # a mixture entry for the baseline's transparent link
MAX_STEPS = 10_000_000
MAX_SEEDS = 64
MAX_SCHEDULE_MS = 10_000.0
MAX_PLAN = 64
PLAN_CREDITS = ("acted", "whole")


def mixture_link(name: str) -> EdgeModel:
    """One entry of a full mixture: a link preset, or ``no-network``."""
    return regime("baseline") if name == NO_NETWORK else preset(name)


def training_edges(name: str, n_envs: int,
                   mixture: tuple[str, ...] = FULL_MIXTURE) -> list[EdgeModel]:
    """The link of each of ``n_envs`` training environments under regime ``name``
    (``full``: environment i runs behind ``mixture[i % len(mixture)]``)."""
    if name not in REGIMES:
        raise ValueError(f"regime={name!r} is not one of {', '.join(REGIMES)}")
    if name == "full":
        return [mixture_link(mixture[i % len(mixture)]) for i in range(n_envs)]
    return [regime(name)] * n_envs


@dataclass(frozen=True)
class CalfTrainConfig:
    """Everything that determines one training run; saved beside the model."""

    env: str
    regime: str
    seed: int
    steps: int
    n_envs: int = 0  # 0: the environment's (``EnvSpec.n_envs``)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    action_schedule_ms: float = 0.0
    plan_length: int = 1
    plan_credit: str = ""  # "": "acted", or "whole" for RecurrentPPO (no per-entry credit)
    init_from: str = ""  # a run directory whose policy training continues from ("": fresh)

    def __post_init__(self) -> None:
        spec = env_spec(self.env)
        if self.n_envs == 0:
            object.__setattr__(self, "n_envs", spec.n_envs)
        if not 0 <= self.action_schedule_ms <= MAX_SCHEDULE_MS:
            raise ValueError(f"action_schedule_ms={self.action_schedule_ms} is outside the "
                             f"allowed range [0, {MAX_SCHEDULE_MS}]")
        schedule_ticks(self.action_schedule_ms, spec.period_ms)
        high = MAX_PLAN if self.action_schedule_ms else 1
        if not 1 <= self.plan_length <= high:
            raise ValueError(f"plan_length={self.plan_length} is outside the allowed range "
                             f"[1, {high}]" + ("" if high > 1 else " without an action schedule"))
        if not self.plan_credit:
            object.__setattr__(self, "plan_credit", "whole" if spec.recurrent else "acted")
        if self.plan_credit not in PLAN_CREDITS:
            raise ValueError(f"plan_credit={self.plan_credit!r} is not one of "
                             f"{', '.join(PLAN_CREDITS)}")
        if spec.recurrent and self.plan_length > 1 and self.plan_credit == "acted":
            raise ValueError(f"plan_credit='acted' needs a feed-forward policy: env={self.env!r} "
                             "trains RecurrentPPO, which credits whole plans ('whole')")
        training_edges(self.regime, 1)
        if not 1 <= self.steps <= MAX_STEPS:
            raise ValueError(f"steps={self.steps} is outside the allowed range [1, {MAX_STEPS}]")
        if not 0 <= self.seed < 2**31:
            raise ValueError(f"seed={self.seed} is outside the allowed range [0, 2^31)")
        if not 1 <= self.n_envs <= 64:
            raise ValueError(f"n_envs={self.n_envs} is outside the allowed range [1, 64]")

    @property
    def credits_acted_entries(self) -> bool:
        """Whether training credits only the plan entries that acted
        (``trainer.lab.calf.plan_ppo``)."""
        return self.plan_length > 1 and self.plan_credit == "acted"

    def delivery(self) -> dict[str, Any]:
        """How actions reach the environment: keyword arguments for the shims and services."""
        return {"action_schedule_ms": self.action_schedule_ms, "plan_length": self.plan_length}


def _linear(start: float) -> Callable[[float], float]:
    return lambda progress: progress * start


def hyperparameters(spec: EnvSpec, scheduled: bool = False,
                    acted_credit: bool = False) -> dict[str, Any]:
    """PPO settings per environment (CartPole: close to the RL Zoo's tuned ones).

    Under an action schedule the policy predicts several periods ahead and plans several
    actions: it gets a wider network and a longer discount. Crediting the entries that acted
    (``trainer.lab.calf.plan_ppo``) gets longer rollouts, so that fewer of a rollout's decisions
    are still waiting for their ticks when it ends.
    """
    if spec.recurrent:
        return {"n_steps": 128, "batch_size": 256, "n_epochs": 4, "learning_rate": 3e-4,
                "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.01, "clip_range": 0.2,
                "policy_kwargs": {"lstm_hidden_size": 128, "net_arch": [64]}}
    return {"n_steps": 256 if acted_credit else 64, "batch_size": 256, "n_epochs": 10,
            "learning_rate": 1e-3, "gamma": 0.99 if scheduled else 0.98, "gae_lambda": 0.8,
            "ent_coef": 0.0, "clip_range": 0.2,
            "policy_kwargs": {"net_arch": [256, 256] if scheduled else [64, 64]}}


def _progress_callback(total: int, label: str):
    """`train`'s progress bar to the budget, and at the end one line on stderr saying how far
    the last rollout ran past it (PPO only stops between rollouts)."""
    from trainer.library.progress import training_progress

    def overshoot(callback: Any) -> None:
        ran, model = callback.num_timesteps, callback.model
        if ran > total:
            rollout = model.n_steps * model.n_envs
            print(f"  {label}: ran {ran} steps, {ran - total} past --steps {total}: PPO "
                  f"collects whole rollouts of {rollout} steps ({model.n_steps} steps x "
                  f"{model.n_envs} envs)", file=sys.stderr, flush=True)

    return training_progress(total, label, on_end=overshoot)


def _checkpoint_callback(every: int, save: Callable[[Any, int], None]):
    from stable_baselines3.common.callbacks import BaseCallback

    class Checkpoint(BaseCallback):
        """Saves a complete run (model and config) every ``every`` environment steps."""

        def __init__(self) -> None:
            super().__init__()
            self._next = every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self._next:
                save(self.model, self.num_timesteps)
                self._next += every
            return True

    return Checkpoint()


def _initial_steps(cfg: CalfTrainConfig) -> int:
    """Steps the policy of ``cfg.init_from`` was trained for (0 for a fresh run); ValueError
    unless it is a run of the same environment."""
    if not cfg.init_from:
        return 0
    init = Path(cfg.init_from)
    if not (init / "config.json").is_file() or not any(
            (init / f).is_file() for f in ("model.json", "model.zip")):
        raise ValueError(f"init_from={cfg.init_from!r} is not a trained run "
                         "(config.json + model.json)")
    before = load_run_config(init)
    if before.env != cfg.env:
        raise ValueError(f"init_from={cfg.init_from!r} trained env={before.env!r}, "
                         f"not env={cfg.env!r}")
    return before.steps


def train_calf(cfg: CalfTrainConfig, out: Path, progress: bool = True,
               checkpoint_every: int = 0) -> Path:
    """Train one policy; writes ``model.json`` + ``model.safetensors`` (the policy loaders
    read), SB3's ``model.zip`` and ``config.json`` into ``out``; returns it.

    ``checkpoint_every`` > 0 also saves the run so far every that many environment steps, as
    ``out/checkpoints/steps<N>`` (each a run directory ``calf eval`` takes, its config's
    ``steps`` the steps trained). With ``cfg.init_from`` training continues from that run's
    policy for ``cfg.steps`` more steps, with this run's settings and a fresh learning-rate
    schedule; the saved ``steps`` count both runs' steps.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from trainer.library.run_files import save_policy

    torch.set_num_threads(1)
    spec = env_spec(cfg.env)
    initial_steps = _initial_steps(cfg)
    edges = training_edges(cfg.regime, cfg.n_envs, spec.full_mixture)
    hp = hyperparameters(spec, scheduled=cfg.action_schedule_ms > 0,
                         acted_credit=cfg.credits_acted_entries) | cfg.hyperparameters

    def factory(i: int):
        return lambda: Monitor(make_env(spec, edges[i], gym_id=spec.training_map(i),
                                        **cfg.delivery()))

    venv = DummyVecEnv([factory(i) for i in range(cfg.n_envs)])
    venv.seed(cfg.seed)
    if cfg.credits_acted_entries:
        from trainer.lab.calf.plan_ppo import ActedEntries, PlanPPO

        venv = ActedEntries(venv, schedule_ticks(cfg.action_schedule_ms, spec.period_ms),
                            spec.period_ms)
    kwargs = dict(hp)
    kwargs["batch_size"] = min(kwargs["batch_size"], kwargs["n_steps"] * cfg.n_envs)
    kwargs["learning_rate"] = _linear(kwargs["learning_rate"])
    kwargs["clip_range"] = _linear(kwargs["clip_range"])
    if spec.recurrent:
        from sb3_contrib import RecurrentPPO

        algo_class: Any = RecurrentPPO
        args: tuple[Any, ...] = ("MlpLstmPolicy", venv)
    elif cfg.credits_acted_entries:
        algo_class, args = PlanPPO, (venv,)
    else:
        algo_class, args = PPO, ("MlpPolicy", venv)
    model = without_stray_logs(algo_class(*args, seed=cfg.seed, device="cpu", verbose=0,
                                          **kwargs))
    if cfg.init_from:
        # the saved network's weights (safetensors), with this run's settings; the optimizer
        # starts afresh, as the learning-rate schedule does
        from trainer.library.run_files import load_weights

        load_weights(model.policy, Path(cfg.init_from) / "model.zip")
    augmentation = spec.augmentation(scheduled=cfg.action_schedule_ms > 0)
    algo = algo_class.__name__
    t0 = time.monotonic()

    def save(trained: Any, steps: int, where: Path) -> None:
        where.mkdir(parents=True, exist_ok=True)
        trained.save(where / "model.zip")
        save_policy(trained, where / "model.zip")
        record = asdict(cfg) | {"steps": initial_steps + steps, "initial_steps": initial_steps,
                                "hyperparameters": hp, "algo": algo,
                                "augmentation": augmentation, "period_ms": spec.period_ms,
                                "train_seconds": time.monotonic() - t0}
        (where / "config.json").write_text(json.dumps(record, indent=2, default=str) + "\n")

    label = f"{cfg.env}/{cfg.regime}/seed{cfg.seed}"
    callbacks = [_progress_callback(cfg.steps, label)] if progress else []
    if checkpoint_every > 0:
        callbacks.append(_checkpoint_callback(
            checkpoint_every,
            lambda m, n: save(m, n, out / "checkpoints" / f"steps{initial_steps + n}")))
    model.learn(cfg.steps, callback=CallbackList(callbacks))
    save(model, cfg.steps, out)
    venv.close()
    return out


def load_run_config(run_dir: Path) -> CalfTrainConfig:
    """The training config saved in ``run_dir/config.json``."""
    raw = json.loads((run_dir / "config.json").read_text())
    return CalfTrainConfig(env=raw["env"], regime=raw["regime"], seed=raw["seed"],
                           steps=raw["steps"], n_envs=raw.get("n_envs", 8),
                           action_schedule_ms=raw.get("action_schedule_ms", 0.0),
                           plan_length=raw.get("plan_length", 1),
                           # runs from before the choice existed credited whole plans
                           plan_credit=raw.get("plan_credit", "whole"),
                           init_from=raw.get("init_from", ""))
