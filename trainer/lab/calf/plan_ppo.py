"""PPO for action plans that credits only the entries of a plan that acted.

Under an action schedule with plans of ``H`` actions (``trainer.lab.calf.virtual_clock``), a
decision's entries act only if the plan arrives in time and no newer plan covers their tick:
on Wi-Fi-degraded entry 0 acts about 88% of the time, entry 1 about 11%, the rest almost
never. Plain PPO treats the whole plan as one action, so every update pushes all ``H`` entries
by the same advantage, and the entries that did not act (most of them) add noise to the
gradient of the shared network without any signal. Here the log-probability of a plan is the
sum over the entries that acted (as in factored action spaces whose unused arguments are
masked); a decision none of whose entries acted (lost, late, overtaken, or its ticks after the
episode's end) carries no policy gradient, only its value target.

Which entries acted comes from the shim's ``info["calf"]``: ``act_entry`` and ``act_age_ms``
name the entry applied at each tick and how many decisions back it was sent. For the last
decisions of a rollout whose ticks have not come yet, entry 0 is assumed to act (the likely
outcome) unless their episode ended.

Inside the rollout buffer an entry that did not act is stored as its action plus ``n`` (the
entry's number of choices); ``PlanPolicy.evaluate_actions`` reads the flag back. Buffers are
internal to training: saved models hold ordinary plans and load as a plain ``PPO``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper


class ActedEntries(VecEnvWrapper):
    """Records which entries of each decision's plan acted, for the rollout being collected.

    Args:
        venv: environments built by ``trainer.lab.calf.virtual_clock.virtual_clock`` with an action
            schedule and plans.
        schedule_ticks: the schedule ``L`` in control periods.
        period_ms: the control period.
    """

    def __init__(self, venv: VecEnv, schedule_ticks: int, period_ms: float) -> None:
        super().__init__(venv)
        nvec = getattr(venv.action_space, "nvec", None)
        if nvec is None or len(nvec) < 2:
            raise ValueError(f"action space {venv.action_space} is not a MultiDiscrete plan")
        self.plan_length = len(nvec)
        self.schedule_ticks = schedule_ticks
        self.period_ms = period_ms
        n = venv.num_envs
        self._episode_step = np.zeros(n, dtype=np.int64)  # decisions so far this episode
        self._obs_tick = np.zeros(n, dtype=np.int64)  # tick of the observation being acted on
        self.acted: list[np.ndarray] = []  # per rollout step: (n_envs, H) bool
        self.first_tick: list[np.ndarray] = []  # per rollout step: (n_envs,), -1 if never sent
        self.episode_over: list[np.ndarray] = []  # per rollout step: (n_envs,) its episode ended

    def start_rollout(self) -> None:
        """Forget the previous rollout's records."""
        self.acted.clear()
        self.first_tick.clear()
        self.episode_over.clear()

    def reset(self) -> Any:
        self._episode_step[:] = 0
        self._obs_tick[:] = 0
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        starter = self._episode_step == 0
        silent = ~starter & (self._obs_tick == 0)
        first = np.where(starter, 0, self._obs_tick + self.schedule_ticks)
        self.first_tick.append(np.where(silent, -1, first))
        self.acted.append(np.zeros((self.num_envs, self.plan_length), dtype=bool))
        self.episode_over.append(np.zeros(self.num_envs, dtype=bool))
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        pos = len(self.acted) - 1
        for env, (done, info) in enumerate(zip(dones, infos, strict=True)):
            calf = info.get("calf")
            if calf is None or "act_entry" not in calf:
                raise ValueError(f"env {env}: info has no calf.act_entry; plan training needs "
                                 "environments built by trainer.lab.calf.virtual_clock.virtual_clock")  # noqa: E501
            entry = calf["act_entry"]
            if entry is not None:
                back = round(calf["act_age_ms"] / self.period_ms)
                if back <= min(pos, self._episode_step[env]):
                    self.acted[pos - back][env, entry] = True
            if done:
                for p in range(pos - min(pos, int(self._episode_step[env])), pos + 1):
                    self.episode_over[p][env] = True
                self._episode_step[env] = 0
                self._obs_tick[env] = 0
            else:
                self._episode_step[env] += 1
                self._obs_tick[env] = int(calf["obs_tick"])
        return obs, rewards, dones, infos

    def acted_mask(self) -> np.ndarray:
        """``(n_steps, n_envs, H)``: the entries that acted, entry 0 assumed where still due."""
        acted = np.stack(self.acted)
        first = np.stack(self.first_tick)
        over = np.stack(self.episode_over)
        last_tick = self._episode_step - 1  # the last tick applied in each ongoing episode
        pending = ~over & (first >= 0) & (first > last_tick[None, :])
        acted[..., 0] |= pending
        return acted


class PlanPolicy(ActorCriticPolicy):
    """An actor-critic policy whose ``evaluate_actions`` counts only the entries that acted."""

    def evaluate_actions(self, obs: th.Tensor, actions: th.Tensor
                         ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        n = th.as_tensor(self.action_space.nvec, device=actions.device, dtype=actions.dtype)
        acted = actions < n
        plan = th.where(acted, actions, actions - n).long()
        features = self.extract_features(obs)
        if self.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
        else:
            pi_features, vf_features = features
            latent_pi = self.mlp_extractor.forward_actor(pi_features)
            latent_vf = self.mlp_extractor.forward_critic(vf_features)
        distribution = self._get_action_dist_from_latent(latent_pi)
        per_entry = th.stack([d.log_prob(a) for d, a in
                              zip(distribution.distribution, th.unbind(plan, dim=1), strict=True)],
                             dim=1)
        log_prob = (per_entry * acted).sum(dim=1)
        return self.value_net(latent_vf), log_prob, distribution.entropy()


class PlanPPO(PPO):
    """PPO over action plans, crediting the entries that acted (see the module docstring).

    ``env`` must be an ``ActedEntries``; the policy is ``PlanPolicy``; everything else as
    ``stable_baselines3.PPO``.
    """

    def __init__(self, env: Any, **kwargs: Any) -> None:
        if not isinstance(env, ActedEntries):
            raise ValueError(f"env={type(env).__name__} is not wrapped in ActedEntries")
        kwargs.pop("policy", None)  # ``load`` names the saved class: always PlanPolicy
        super().__init__(PlanPolicy, env, **kwargs)
        self._acted_env = env

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_acted_env"]

    def collect_rollouts(self, env: Any, callback: Any, rollout_buffer: Any,
                         n_rollout_steps: int) -> bool:
        self._acted_env.start_rollout()
        if not super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps):
            return False
        self._mark_acted(rollout_buffer)
        return True

    def _mark_acted(self, buf: Any) -> None:
        """Flag the entries that did not act and recompute the old log-probabilities."""
        acted = self._acted_env.acted_mask()
        nvec = np.asarray(self.action_space.nvec, dtype=buf.actions.dtype)
        buf.actions = np.where(acted, buf.actions, buf.actions + nvec)
        obs = th.as_tensor(buf.observations.reshape(-1, *buf.obs_shape), device=self.device)
        actions = th.as_tensor(buf.actions.reshape(-1, buf.action_dim), device=self.device)
        with th.no_grad():
            _, log_prob, _ = self.policy.evaluate_actions(obs, actions)
        buf.log_probs = log_prob.cpu().numpy().reshape(buf.log_probs.shape)
