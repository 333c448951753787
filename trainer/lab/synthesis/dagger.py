"""A teacher imitated from the privileged expert: DAgger into the pipeline's SB3 PPO policy.

The student is exactly the teacher ``train_teacher`` builds (``teacher.new_model``: SB3 PPO,
``GridExtractor``, linear heads, on the 7x7x3 view), so rollouts, saliency, masking and the
baselines take it unchanged. Iteration 0 rolls out the expert; iteration i > 0 acts, step by
step, with the expert's action with probability beta_i = 0.5**i and the student's sampled
action otherwise. Every visited observation is labelled with the expert's action and added to
the dataset; after each iteration the policy head is trained by cross-entropy on the whole
dataset and the value head by mean-squared error on the discounted return of the step's
episode (so an optional PPO fine-tune after DAgger starts from a fitted critic).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.lab.imitation import ImitationRound, ImitationStudent, imitate
from trainer.lab.synthesis.expert import Expert, check_view
from trainer.lab.synthesis.grid_envs import make_env
from trainer.lab.synthesis.rollouts import discounted_returns
from trainer.lab.synthesis.unit_pretraining import value_loss


@dataclass
class DaggerConfig:
    """DAgger's budget: ``steps`` environment steps split over ``iterations``."""

    steps: int = 100_000
    iterations: int = 6
    epochs: int = 3
    batch: int = 512
    lr: float = 1e-3
    gamma: float = 0.99
    view: str = "explore"
    ppo_steps: int = 0
    seed: int = 0


def _episodes(env: Any, expert: Expert, model: Any, beta: float, steps: int,
              rng: np.random.Generator, seed: int, gamma: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[bool]]:
    """Whole episodes until ``steps`` steps: observations, expert labels, returns, successes."""
    obs_l: list[np.ndarray] = []
    lab_l: list[int] = []
    ret_l: list[float] = []
    wins: list[bool] = []
    policy = model.policy
    while len(obs_l) < steps:
        obs, _ = env.reset(seed=seed + len(wins))
        expert.reset(obs)
        done, rewards = False, []
        while not done:
            label = expert.act()
            if rng.random() < beta:
                action = label
            else:
                with torch.no_grad():
                    x = torch.as_tensor(obs[None], dtype=torch.float32)
                    logits = policy.get_distribution(x).distribution.logits[0]
                p = torch.softmax(logits, -1).numpy().astype(np.float64)
                action = int(rng.choice(len(p), p=p / p.sum()))
            obs_l.append(obs)
            lab_l.append(label)
            obs, r, term, trunc, _ = env.step(action)
            expert.observe(obs)
            rewards.append(float(r))
            done = term or trunc
        ret_l.extend(discounted_returns(rewards, gamma))
        wins.append(sum(rewards) > 0)
    return (np.asarray(obs_l, np.uint8), np.asarray(lab_l, np.int64),
            np.asarray(ret_l, np.float32), wins)


def _fit(model: Any, obs: np.ndarray, labels: np.ndarray, returns: np.ndarray,
         cfg: DaggerConfig, gen: torch.Generator) -> float:
    """Cross-entropy (policy) + 0.5 MSE (value) epochs over the dataset; last epoch's CE."""
    policy = model.policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    x_all = torch.as_tensor(obs, dtype=torch.float32)
    y_all = torch.as_tensor(labels)
    g_all = torch.as_tensor(returns)
    ce_sum, n = 0.0, 0
    for epoch in range(cfg.epochs):
        order = torch.randperm(len(labels), generator=gen)
        for i in range(0, len(order), cfg.batch):
            idx = order[i:i + cfg.batch]
            values, logp, _ = policy.evaluate_actions(x_all[idx], y_all[idx])
            ce = -logp.mean()
            loss = ce + value_loss(values.flatten(), g_all[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            if epoch == cfg.epochs - 1:
                ce_sum += ce.item() * len(idx)
                n += len(idx)
    policy.eval()
    return ce_sum / max(n, 1)


def train_dagger(env_id: str, cfg: DaggerConfig, path: Path,
                 log: Callable[[str], None] = print) -> dict[str, Any]:
    """Imitate the expert of ``env_id`` by DAgger (then ``cfg.ppo_steps`` of PPO), save the SB3
    model to ``path``; returns the per-iteration history and the expert's own success."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from trainer.lab.synthesis.teacher import N_ENVS, new_model, save_teacher

    check_view(cfg.view)
    if cfg.steps < cfg.iterations or cfg.iterations < 1:
        raise ValueError(f"teacher_steps={cfg.steps} must be >= dagger iterations "
                         f"{cfg.iterations} >= 1")
    env = make_env(env_id)
    expert = Expert(env, cfg.view)  # refuses an environment without an expert
    vec = DummyVecEnv([lambda: make_env(env_id)] * N_ENVS)  # the shape PPO's settings fit
    model = new_model(vec, cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    per_iter = cfg.steps // cfg.iterations
    data: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    history: list[dict[str, Any]] = []

    class SynthStudent(ImitationStudent):  # this student's part of the one imitation loop
        def __init__(self) -> None:
            self.wins: list[bool] = []  # the latest round's episodes

        def collect(self, index: int, beta: float) -> int:
            obs, lab, ret, self.wins = _episodes(env, expert, model, beta, per_iter, rng,
                                                 cfg.seed + 10_000 * index, cfg.gamma)
            data.append((obs, lab, ret))
            return len(lab)

        def fit(self, index: int) -> list[float]:
            return [_fit(model, *(np.concatenate(parts) for parts in zip(*data, strict=True)),
                         cfg, gen)]

        def report(self, done: ImitationRound, started: float) -> None:
            it, beta, wins, ce = done.index, done.beta, self.wins, done.losses[0]
            rec = {"iteration": it, "beta": beta, "steps": int(done.samples),
                   "episodes": len(wins), "success_pct": 100.0 * float(np.mean(wins)),
                   "dataset": int(sum(len(d[1]) for d in data)), "cross_entropy": ce}
            history.append(rec)
            log(f"    dagger {it + 1}/{cfg.iterations}: beta {beta:.3f}, success "
                f"{rec['success_pct']:.1f}% over {len(wins)} episodes (acting policy), "
                f"dataset {rec['dataset']}, cross-entropy {ce:.3f}")

    try:
        imitate(SynthStudent(), cfg.iterations, beta_decay=0.5)
    finally:
        env.close()
        vec.close()
    if cfg.ppo_steps > 0:
        ppo_vec = VecMonitor(DummyVecEnv([lambda: make_env(env_id)] * N_ENVS))
        ppo_vec.seed(cfg.seed)
        model.set_env(ppo_vec)
        model.learn(total_timesteps=cfg.ppo_steps, reset_num_timesteps=False)
        ppo_vec.close()
    save_teacher(model, path)
    return {"history": history, "expert_success_pct": history[0]["success_pct"]}
