"""Routing metrics on synthetic routing sequences, and the anti-collapse penalty by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer.library.routing import UsagePenalty, hard_metrics, soft_metrics, switching_penalty
from trainer.library.routing import usage_entropy as entropy
from trainer.library.routing.ppo import gae


def test_hard_metrics_of_fixed_horizon_calls():
    # episode 0: experts 0,0,1 for 10 steps each; episode 1: expert 2 for 10 steps then 5 steps
    active = [0] * 20 + [1] * 10 + [2] * 15
    episode = [0] * 30 + [1] * 15
    calls = [(10, True), (10, True), (10, True), (10, True), (5, False)]
    m = hard_metrics(active, episode, calls, k=3)
    assert m.usage == pytest.approx([20 / 45, 10 / 45, 15 / 45])
    p = np.array([20, 10, 15]) / 45
    assert m.usage_entropy == pytest.approx(float(-(p * np.log(p)).sum()))
    assert m.switch_rate == pytest.approx(1 / 45)  # 0->1 only; the episode change is no switch
    assert m.mean_call_duration == pytest.approx(9.0)
    assert m.forced_returns_pct == pytest.approx(80.0)
    assert m.expert_fp_per_step == 1.0 and m.router_fp_per_step == pytest.approx(5 / 45)


def test_switch_rate_is_one_over_h_when_every_call_switches():
    h = 10
    active = np.repeat(np.arange(20) % 6, h)
    m = hard_metrics(active, np.zeros_like(active), [(h, True)] * 20, k=6)
    assert m.switch_rate == pytest.approx(19 / 200)  # 19 switches in 200 steps, -> 1/H
    assert m.router_fp_per_step == pytest.approx(1 / h)


def test_soft_metrics_count_all_or_top_k_experts():
    w = np.array([[0.7, 0.3, 0.0], [0.2, 0.8, 0.0], [0.1, 0.9, 0.0], [0.6, 0.4, 0.0]])
    m = soft_metrics(w, [0, 0, 0, 1])
    assert m.usage == pytest.approx([0.4, 0.6, 0.0])
    assert m.usage_entropy == pytest.approx(-(0.4 * math.log(0.4) + 0.6 * math.log(0.6)))
    assert m.switch_rate == pytest.approx(1 / 4)  # argmax 0->1 inside episode 0 only
    assert (m.expert_fp_per_step, m.router_fp_per_step) == (3.0, 1.0)
    assert soft_metrics(w, [0] * 4, top_k=2).expert_fp_per_step == 2.0


def test_usage_entropy_bounds():
    assert entropy([1, 1, 1, 1, 1, 1]) == pytest.approx(math.log(6))
    assert entropy([5, 0, 0]) == 0.0 and entropy([0, 0]) == 0.0


def test_anti_collapse_penalty_by_hand():
    pen = UsagePenalty()  # u_min .10, u_max .40, under 5, over 10, coef 5
    uniform = torch.full((4, 6), 1 / 6)
    assert float(pen(uniform)) == 0.0
    collapsed = torch.tensor([[1.0, 0, 0, 0, 0, 0]] * 3)
    # five unused experts: 5 * 5 * 0.1^2 = 0.25; one at 1.0: 10 * 0.6^2 = 3.6; times 5
    assert float(pen(collapsed)) == pytest.approx(5 * (0.25 + 3.6))
    # batch means: [0.5, 0.5, 0, 0, 0, 0] -> 4 under (4*5*0.01=0.2), 2 over (2*10*0.01=0.2)
    halves = torch.tensor([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0]])
    assert float(pen(halves)) == pytest.approx(5 * (0.2 + 0.2))


def test_anti_collapse_gradient_pushes_towards_balance():
    logits = torch.tensor([[3.0, 0, 0, 0, 0, 0]], requires_grad=True)
    UsagePenalty()(torch.softmax(logits, -1)).backward()
    assert logits.grad[0, 0] > 0 and (logits.grad[0, 1:] < 0).all()


def test_bad_usage_bounds_are_refused():
    with pytest.raises(ValueError, match="u_min=0.5, u_max=0.2"):
        UsagePenalty(u_min=0.5, u_max=0.2)


def test_switching_penalty():
    assert switching_penalty(None, 3, 0.1) == 0.0
    assert switching_penalty(3, 3, 0.1) == 0.0
    assert switching_penalty(2, 3, 0.1) == -0.1


def test_call_level_gae_discounts_by_gamma_to_dt():
    # two calls of 10 and 5 steps, the second terminal; lambda = 1 gives Monte Carlo returns
    g = 0.9
    adv, ret = gae(np.array([1.0, 2.0]), np.array([0.5, 0.25]), np.zeros(2),
                   np.array([False, True]), np.array([False, True]), g, 1.0,
                   dt=np.array([10, 5]))
    assert ret[1] == pytest.approx(2.0)
    assert ret[0] == pytest.approx(1.0 + g ** 10 * 2.0)
    assert adv[0] == pytest.approx(ret[0] - 0.5)
