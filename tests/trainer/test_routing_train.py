"""The training template end to end (tiny budgets) and the router SMDP environment."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from trainer.library.graph import Decision, RuleUnit
from trainer.library.routing import RouterEnv
from trainer.library.sb3_logs import without_stray_logs


def _minigrid():
    import minigrid  # noqa: F401
    from minigrid.wrappers import ImgObsWrapper

    return ImgObsWrapper(gym.make("MiniGrid-Empty-5x5-v0"))


def _cartpole_units():
    return [RuleUnit("left", lambda o, c: Decision.act(0)),
            RuleUnit("right", lambda o, c: Decision.act(1)),
            RuleUnit("lean", lambda o, c: Decision.act(int(o[2] > 0)))]


def test_router_env_passes_the_checker_and_runs_calls():
    env = RouterEnv(gym.make("CartPole-v1"), _cartpole_units(), horizon=5, gamma=0.5)
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    _, reward, term, trunc, info = env.step(2)
    assert info["dt"] == 5 and info["call_return"] == 5.0
    assert reward == pytest.approx(sum(0.5 ** j for j in range(5)))
    assert env.action_space.n == 3


def test_router_env_trains_with_sb3_ppo():
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = RouterEnv(gym.make("CartPole-v1"), _cartpole_units(), horizon=4)
    model = without_stray_logs(PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=2, seed=0,
                                   device="cpu"))
    model.learn(256)
    action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
    assert 0 <= int(action) < 3


def test_router_env_refuses_routing_units():
    env = RouterEnv(gym.make("CartPole-v1"), [RuleUnit("r", lambda o, c: Decision.ret())], 3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="may only act"):
        env.step(0)


def test_hard_routing_template_updates_units_and_router():
    from trainer.library.routing.hard import HardConfig, HardRouting

    torch.set_num_threads(1)
    hr = HardRouting(_minigrid, HardConfig(k=3, horizon=4, steps=256, n_steps=128, seed=0))
    before = [p.detach().clone() for p in hr.router_net.parameters()]
    expert_before = [next(n.parameters()).detach().clone() for n in hr.expert_nets]
    hr.train()
    assert len(hr.history) == 2 and hr.history[-1]["steps"] == 256
    assert any(not torch.equal(a, b) for a, b in zip(before, hr.router_net.parameters(),
                                                     strict=True))
    assert any(not torch.equal(a, next(n.parameters())) for a, n in
               zip(expert_before, hr.expert_nets, strict=True))
    returns, m = hr.evaluate(2, seed=5, env_fn=_minigrid, greedy=False)
    assert len(returns) == 2
    assert m.expert_fp_per_step == 1.0 and m.mean_call_duration <= 4.0
    assert m.router_fp_per_step == pytest.approx(1 / 4, abs=0.1)


def test_soft_mixture_top_k_runs_only_k_experts():
    from trainer.library.routing.nets import GridActorCritic, SoftMixture, grid_tensor

    torch.manual_seed(0)
    mix = SoftMixture(GridActorCritic(6), [GridActorCritic(3) for _ in range(6)], top_k=2)
    x = grid_tensor(np.zeros((7, 7, 3), np.uint8))
    log_probs, w, ran = mix.act_one(x)
    assert ran == 2 and int((w > 0).sum()) == 2 and float(w.sum()) == pytest.approx(1.0)
    full, _ = mix(x)
    assert torch.allclose(full[0], log_probs, atol=1e-5)
    assert float(log_probs.exp().sum()) == pytest.approx(1.0, abs=1e-5)
