"""Which network pathology breaks delayed CartPole control, and which delivery rule repairs it.

A model-predictive controller that knows CartPole's physics (it rolls the state it observed
forward through the actions it expects to be applied, then pushes by a fixed linear rule)
runs behind the virtual-clock shim on each link below, under two delivery rules:

- ``newest``: the thesis's rule, the newest arrived action applies (the controller assumes
  the mean downlink delay);
- ``schedule+plans``: every action applies exactly ``--schedule-ms`` after its observation,
  each decision a plan of ``--plan-length`` actions (without plans, a schedule cannot open an
  episode: the starter would be held for the whole schedule).

No learning is involved, so the table isolates what the delivery rule leaves predictable.

    .venv/bin/python bench/calf_delivery.py [--episodes 30]

Writes bench/results/calf_delivery.{md,json,png}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from calf_common import RESULTS, write  # noqa: E402

from trainer.lab.calf.virtual_clock import virtual_clock  # noqa: E402
from trainer.library.net import (  # noqa: E402
    BernoulliLoss,
    ConstantDelay,
    EdgeModel,
    LinkModel,
    NoLoss,
    NormalDelay,
    preset,
)

PERIOD = 20.0
GAINS = np.array([0.1, 0.5, 10.0, 2.0])  # push right when GAINS . state > 0
HISTORY = 16
# Wi-Fi-degraded per direction (round trip 80 +- 40 ms, 10%): N(40, 28.3^2) ms, 5.13% loss.
_JITTERY, _STEADY = NormalDelay(40.0, 28.28), ConstantDelay(40.0)
_LOSS = BernoulliLoss(0.0513)


def links() -> dict[str, EdgeModel]:
    """The links compared: Wi-Fi-degraded and each of its pathologies alone."""
    def edge(up_delay, down_delay, loss) -> EdgeModel:
        return EdgeModel(LinkModel(up_delay, loss), LinkModel(down_delay, loss))

    return {
        "Wi-Fi-degraded": preset("wifi-degraded"),
        "constant 80 ms": edge(_STEADY, _STEADY, NoLoss()),
        "constant 80 ms, 10% loss": edge(_STEADY, _STEADY, _LOSS),
        "jitter on the uplink only": edge(_JITTERY, _STEADY, NoLoss()),
        "jitter on the downlink only": edge(_STEADY, _JITTERY, NoLoss()),
        "80 +- 40 ms, no loss": edge(_JITTERY, _JITTERY, NoLoss()),
    }


def physics(state: np.ndarray, push_right: int) -> np.ndarray:
    """One CartPole-v1 Euler step (gymnasium's equations and constants)."""
    x, x_dot, theta, theta_dot = state
    force = 10.0 if push_right else -10.0
    cos, sin = np.cos(theta), np.sin(theta)
    temp = (force + 0.05 * theta_dot**2 * sin) / 1.1
    theta_acc = (9.8 * sin - cos * temp) / (0.5 * (4.0 / 3.0 - 0.1 * cos**2 / 1.1))
    x_acc = temp - 0.05 * theta_acc * cos / 1.1
    return np.array([x + 0.02 * x_dot, x_dot + 0.02 * x_acc, theta + 0.02 * theta_dot,
                     theta_dot + 0.02 * theta_acc])


def _pushes(one_hot: np.ndarray) -> list[int | None]:
    """Actions from one-hot rows (None where nothing was sent)."""
    return [None if row.sum() == 0 else int(row[1] > 0.5) for row in one_hot]


def decide_newest(obs: np.ndarray, down_ticks: int) -> int:
    """Newest-arrival rule: assume each action lands ``down_ticks`` after it was sent."""
    state, age = obs[:4], int(round(obs[-1]))
    sent = _pushes(obs[4:-1].reshape(HISTORY, 2))  # oldest first; sent[-j]: j ticks ago
    for i in range(-age, down_ticks):
        j = down_ticks - i
        push = sent[-j] if j <= HISTORY else None
        state = physics(state, push or 0)
    return int(GAINS @ state > 0)


def decide_scheduled(obs: np.ndarray, ticks: int, plan: int) -> int | np.ndarray:
    """Schedule rule: the actions due before ours are known; plan ``plan`` ticks ahead.

    Nothing scheduled yet means this is the starter, which applies from the reset tick on.
    """
    state = obs[:4]
    due = _pushes(obs[4:4 + 2 * ticks].reshape(ticks, 2))
    last = 0
    for push in due if any(p is not None for p in due) else []:
        last = last if push is None else push
        state = physics(state, last)
    actions = []
    for _ in range(plan):
        actions.append(int(GAINS @ state > 0))
        state = physics(state, actions[-1])
    return actions[0] if plan == 1 else np.array(actions)


def mean_return(edge: EdgeModel, rule: str, episodes: int, schedule_ms: float,
                plan_length: int) -> float:
    ticks = round(schedule_ms / PERIOD)
    if rule == "newest":
        env = virtual_clock(gym.make("CartPole-v1"), edge, action_history=HISTORY,
                            age_feature=True)
        decide = lambda obs: decide_newest(obs, 2)  # noqa: E731
    else:
        env = virtual_clock(gym.make("CartPole-v1"), edge, age_feature=True,
                            action_schedule_ms=schedule_ms, plan_length=plan_length)
        decide = lambda obs: decide_scheduled(obs, ticks, plan_length)  # noqa: E731
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=100_000 + ep)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(decide(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--schedule-ms", type=float, default=160.0)
    p.add_argument("--plan-length", type=int, default=10)
    args = p.parse_args()
    rules = ("newest", "schedule+plans")
    table = {name: {rule: mean_return(edge, rule, args.episodes, args.schedule_ms,
                                      args.plan_length) for rule in rules}
             for name, edge in links().items()}
    lines = ["| link (round trip) | " + " | ".join(rules) + " |", "|---" * (len(rules) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(f"{row[r]:.0f}" for r in rules) + " |"
              for name, row in table.items()]
    md = "\n\n".join([
        f"Model-predictive CartPole controller (physics known, no learning), mean return over "
        f"{args.episodes} episodes; schedule {args.schedule_ms:g} ms, plans of "
        f"{args.plan_length}.", "\n".join(lines)])
    _plot(table, rules, RESULTS / "calf_delivery.png")
    write("calf_delivery", md, {"returns": table, "episodes": args.episodes,
                                "schedule_ms": args.schedule_ms,
                                "plan_length": args.plan_length})
    return 0


def _plot(table: dict[str, dict[str, float]], rules: tuple[str, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.8))
    x = np.arange(len(table))
    for i, rule in enumerate(rules):
        ax.bar(x + (i - 0.5) * 0.38, [row[rule] for row in table.values()], 0.38, label=rule)
    ax.set_xticks(x, list(table), rotation=15, ha="right", fontsize=8)
    ax.set_ylabel("mean return (max 500)")
    ax.set_title("Predictive CartPole control by link and delivery rule")
    ax.set_ylim(0, 580)
    ax.legend(fontsize=8, loc="upper center", ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
