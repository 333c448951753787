"""`pinfactory calf`: network-aware training and evaluation across deployment modes.

    pinfactory calf train --regime full --env cartpole --seeds 0 1 2 --steps 150000 --out runs/full
    pinfactory calf eval runs --episodes 50 --rt-episodes 3

``train`` writes ``OUT/seed<N>/model.zip`` and ``config.json`` per seed. ``eval`` finds every
trained run under DIR, evaluates it in each mode (virtual-clock episodes: ``--episodes``;
real-time episodes, which take up to 10 s each on CartPole: ``--rt-episodes``), writes
``eval.json`` per run and ``DIR/eval_summary.json``, and prints a table with the sim-to-real
gap and its paired t-test across seeds.
"""

from __future__ import annotations

import argparse

_REGIMES = ("baseline", "delay-only", "full", "latency-only", "stochastic", "loss-only")
_ENVS = ("cartpole", "doorkey", "doorkey-5x5")
_PLAN_CREDITS = ("acted", "whole")  # trainer.calf.training.PLAN_CREDITS, without its imports
_ACTIONS = ("greedy", "sampled")  # trainer.calf.policy.ACTION_CHOICES
_MODES = ("sim-clean", "sim-net", "sim-degraded", "rt-ethernet", "rt-wifi-normal",
          "rt-wifi-degraded")
MAX_EPISODES = 10_000
# PPO settings `calf train --set` may override, with their allowed ranges
_TUNABLE: dict[str, tuple[type, float, float]] = {
    "n_steps": (int, 1, 100_000), "batch_size": (int, 1, 1_000_000), "n_epochs": (int, 1, 100),
    "learning_rate": (float, 1e-8, 1.0), "gamma": (float, 0.0, 1.0),
    "gae_lambda": (float, 0.0, 1.0), "ent_coef": (float, 0.0, 1.0),
    "clip_range": (float, 1e-6, 10.0),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``train`` and ``eval`` subcommands."""
    sub = parser.add_subparsers(dest="calf_command", required=True)
    t = sub.add_parser("train", help="train policies under a network regime")
    t.add_argument("--regime", required=True, help=f"one of {', '.join(_REGIMES)}")
    t.add_argument("--env", default="cartpole", help=f"one of {', '.join(_ENVS)}")
    t.add_argument("--seeds", type=int, nargs="+", default=[0])
    t.add_argument("--steps", type=int, default=150_000, help="environment steps per seed")
    t.add_argument("--n-envs", type=int, default=0,
                   help="vectorised environments (default 0: the environment's, cartpole 8, "
                        "doorkey 12)")
    t.add_argument("--action-schedule-ms", type=float, default=0.0,
                   help="apply each action this long after its observation was sent (a whole "
                        "number of control periods; 0: as it arrives, the thesis's rule)")
    t.add_argument("--plan-length", type=int, default=1,
                   help="with a schedule: actions per decision, for consecutive ticks")
    t.add_argument("--plan-credit", default="",
                   help=f"with plans, one of {', '.join(_PLAN_CREDITS)}: credit only the "
                        "entries that acted, or the whole plan (plain PPO); default acted, "
                        "whole for doorkey's recurrent policy")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override a PPO setting, repeatable; one of {', '.join(_TUNABLE)}")
    t.add_argument("--init-from", default="", metavar="RUN",
                   help="continue training RUN's policy (same env) for --steps more steps, with "
                        "this run's regime and settings and a fresh learning-rate schedule")
    t.add_argument("--out", required=True, help="output directory (one seed<N> folder each)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="also save the run so far every N steps (OUT/seed<S>/checkpoints/)")

    e = sub.add_parser("eval", help="evaluate trained policies across deployment modes")
    e.add_argument("dir", help="directory holding trained runs (searched recursively)")
    e.add_argument("--episodes", type=int, default=50, help="virtual-clock episodes per mode")
    e.add_argument("--rt-episodes", type=int, default=3, help="real-time episodes per link")
    e.add_argument("--rt-max-steps", type=int, default=None,
                   help="cap on real-time episode length (default: the environment's own)")
    e.add_argument("--modes", nargs="+", default=list(_MODES), help=f"of {', '.join(_MODES)}")
    e.add_argument("--transport", default="udp", help="bridge transport: udp or tcp")
    e.add_argument("--actions", default="",
                   help="greedy (the most likely) or sampled from the policy; default the "
                        "environment's: cartpole greedy, doorkey sampled")
    e.add_argument("--link", default="auto",
                   help="where real-time modes run: netns (two network namespaces joined by a "
                        "veth pair; needs root), loopback, or auto (netns where possible)")


def _check_choice(field: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{field}={value!r} is not one of {', '.join(allowed)}")


def _check_range(field: str, value: int, low: int, high: int) -> None:
    if not low <= value <= high:
        raise ValueError(f"{field}={value} is outside the allowed range [{low}, {high}]")


def parse_overrides(items: list[str]) -> dict[str, int | float]:
    """``--set KEY=VALUE`` items as PPO settings; ValueError naming the bad item otherwise."""
    out: dict[str, int | float] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in _TUNABLE:
            raise ValueError(f"--set={item!r} must be KEY=VALUE with KEY one of "
                             f"{', '.join(_TUNABLE)}")
        kind, low, high = _TUNABLE[key]
        try:
            value = kind(text) if kind is float else int(text, 10)
        except ValueError:
            noun = "an integer" if kind is int else "a number"
            raise ValueError(f"--set {key}={text!r} is not {noun}") from None
        if not low <= value <= high:
            raise ValueError(f"--set {key}={value} is outside the allowed range [{low}, {high}]")
        out[key] = value
    return out


def validate(args: argparse.Namespace) -> None:
    """Raise ValueError naming the field, the value and the limit for any bad argument."""
    if args.calf_command == "train":
        _check_choice("--regime", args.regime, _REGIMES)
        _check_choice("--env", args.env, _ENVS)
        _check_range("--steps", args.steps, 1, 10_000_000)
        _check_range("--n-envs", args.n_envs, 0, 64)
        _check_range("--checkpoint-every", args.checkpoint_every, 0, 10_000_000)
        if args.plan_credit:
            _check_choice("--plan-credit", args.plan_credit, _PLAN_CREDITS)
        parse_overrides(args.set)
        if len(set(args.seeds)) != len(args.seeds):
            raise ValueError(f"--seeds={args.seeds} repeats a seed; each must be unique")
        for s in args.seeds:
            _check_range("--seeds", s, 0, 2**31 - 1)
        return
    _check_range("--episodes", args.episodes, 1, MAX_EPISODES)
    _check_range("--rt-episodes", args.rt_episodes, 0, MAX_EPISODES)
    if args.rt_max_steps is not None:
        _check_range("--rt-max-steps", args.rt_max_steps, 1, 100_000)
    for m in args.modes:
        _check_choice("--modes", m, _MODES)
    _check_choice("--transport", args.transport, ("udp", "tcp"))
    _check_choice("--link", args.link, ("auto", "netns", "loopback"))
    if args.actions:
        _check_choice("--actions", args.actions, _ACTIONS)


def run(args: argparse.Namespace) -> int:
    """Run ``calf train`` or ``calf eval``; returns the exit status."""
    validate(args)
    from pathlib import Path

    if args.calf_command == "train":
        from trainer.calf.training import TrainConfig, train

        out = Path(args.out)
        for seed in args.seeds:
            cfg = TrainConfig(env=args.env, regime=args.regime, seed=seed, steps=args.steps,
                              n_envs=args.n_envs, action_schedule_ms=args.action_schedule_ms,
                              plan_length=args.plan_length, plan_credit=args.plan_credit,
                              hyperparameters=parse_overrides(args.set),
                              init_from=args.init_from)
            print(f"training {args.env} / {args.regime} / seed {seed}: {args.steps} steps",
                  flush=True)
            path = train(cfg, out / f"seed{seed}", progress=not args.quiet,
                         checkpoint_every=args.checkpoint_every)
            print(f"  saved {path / 'model.zip'}", flush=True)
        return 0

    from trainer.calf.report import evaluate_tree

    root = Path(args.dir)
    if not root.is_dir():
        raise ValueError(f"dir={str(root)!r} is not a directory")
    modes = tuple(m for m in args.modes if args.rt_episodes > 0 or not m.startswith("rt-"))
    table = evaluate_tree(root, modes, args.episodes, args.rt_episodes, args.rt_max_steps,
                          args.transport, args.link, args.actions)
    print(table)
    return 0
