"""`pinfactory calf`: network-aware training and evaluation across deployment modes.

    pinfactory calf train --regime full --env cartpole --seeds 0 1 2 --steps 150000 --out runs/full
    pinfactory calf eval runs --episodes 50 --rt-episodes 3

``train`` writes ``OUT/seed<N>/model.json``, ``model.safetensors`` (the policy, which
``eval`` and ``serve`` read), SB3's ``model.zip`` and ``config.json`` per seed. ``eval`` finds every
trained run under DIR, evaluates it in each mode (virtual-clock episodes: ``--episodes``;
real-time episodes, which take up to 10 s each on CartPole: ``--rt-episodes``), writes
``eval.json`` per run and ``DIR/eval_summary.json``, and prints a table with the sim-to-real
gap and its paired t-test across seeds.
"""

from __future__ import annotations

import argparse

from device.schema import Bool, Float, Int, Key, List, Schema, Str, Table, flags_from_schema
from trainer.commands.options import add_trust_pickle
from trainer.lab.calf.modes import MODES as _MODES
from trainer.library.net.names import REGIMES as _REGIMES

_ENVS = ("cartpole", "doorkey", "doorkey-5x5")
# trainer.lab.calf.calf_training.PLAN_CREDITS, without its imports
_PLAN_CREDITS = ("acted", "whole")
_ACTIONS = ("greedy", "sampled")  # trainer.lab.calf.policy.ACTION_CHOICES
MAX_EPISODES = 10_000
# PPO settings `calf train --set` may override, with their allowed ranges
_TUNABLE: dict[str, tuple[type, float, float]] = {
    "n_steps": (int, 1, 100_000), "batch_size": (int, 1, 1_000_000), "n_epochs": (int, 1, 100),
    "learning_rate": (float, 1e-8, 1.0), "gamma": (float, 0.0, 1.0),
    "gae_lambda": (float, 0.0, 1.0), "ent_coef": (float, 0.0, 1.0),
    "clip_range": (float, 1e-6, 10.0),
}

# `calf train --config FILE`: the same options as the flags, typed here; the defaults are the
# flags' too. Choices and ranges are checked by validate() for flags and file alike.
TRAIN_SCHEMA = Schema("calf-train", Table((
    Key("regime", Str(), doc=f"network regime: {', '.join(_REGIMES)}"),
    Key("env", Str(), "cartpole", f"environment: {', '.join(_ENVS)}, or its Gymnasium id"),
    Key("seeds", List(Int()), [0], "one run per seed"),
    Key("steps", Int(), 150_000, "environment steps per seed"),
    Key("n_envs", Int(), 0, "vectorised environments; 0: the environment's"),
    Key("action_schedule_ms", Float(), 0.0, "apply each action this long after its "
        "observation was sent; 0: as it arrives"),
    Key("plan_length", Int(), 1, "with a schedule: actions per decision"),
    Key("plan_credit", Str(), "", f"with plans: {' or '.join(_PLAN_CREDITS)}; empty: the "
        "environment's default"),
    Key("set", List(Str()), [], f"PPO settings as KEY=VALUE, KEY one of {', '.join(_TUNABLE)}"),
    Key("init_from", Str(), "", "continue training this run's policy"),
    Key("out", Str(), doc="output directory (one seed<N> folder each)"),
    Key("quiet", Bool(), False, "no progress bar"),
    Key("checkpoint_every", Int(), 0, "also save the run every N steps; 0: never"),
), "Every key is also a flag of `pinfactory calf train` (`n_envs` is `--n-envs`); a flag "
   "given overrides the file."),
    "`pinfactory calf train --config FILE`: network-aware training runs.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``train`` and ``eval`` subcommands."""
    sub = parser.add_subparsers(dest="calf_command", required=True)
    t = sub.add_parser("train", help="train policies under a network regime")
    t.add_argument("--config", help="TOML file with any of the options below (flags given "
                                    "override it; keys: docs/config.md)")
    t.add_argument("--regime", help=f"one of {', '.join(_REGIMES)}")
    t.add_argument("--env", "--task", dest="env",
                   help=f"one of {', '.join(_ENVS)}, or the Gymnasium id of one "
                        "(CartPole-v1, MiniGrid-DoorKey-8x8-v0, ...)")
    t.add_argument("--seeds", "--seed", dest="seeds", type=int, nargs="+",
                   help="one run per seed")
    t.add_argument("--steps", type=int, help="environment steps per seed")
    t.add_argument("--n-envs", type=int,
                   help="vectorised environments (default 0: the environment's, cartpole 8, "
                        "doorkey 12)")
    t.add_argument("--action-schedule-ms", type=float,
                   help="apply each action this long after its observation was sent (a whole "
                        "number of control periods; 0: as it arrives, the thesis's rule)")
    t.add_argument("--plan-length", type=int,
                   help="with a schedule: actions per decision, for consecutive ticks")
    t.add_argument("--plan-credit",
                   help=f"with plans, one of {', '.join(_PLAN_CREDITS)}: credit only the "
                        "entries that acted, or the whole plan (plain PPO); default acted, "
                        "whole for doorkey's recurrent policy")
    t.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help=f"override a PPO setting, repeatable; one of {', '.join(_TUNABLE)}")
    t.add_argument("--init-from", metavar="RUN",
                   help="continue training RUN's policy (same env) for --steps more steps, with "
                        "this run's regime and settings and a fresh learning-rate schedule")
    t.add_argument("--out", help="output directory (one seed<N> folder each)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.add_argument("--checkpoint-every", type=int, metavar="N",
                   help="also save the run so far every N steps (OUT/seed<S>/checkpoints/)")
    flags_from_schema(t, TRAIN_SCHEMA.table)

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
    add_trust_pickle(e, "evaluate runs that have only SB3's model.zip")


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
        from trainer.lab.calf.calf_envs import calf_env

        args.env = calf_env(args.env, "--env")  # a Gymnasium id or another table's name too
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
    if args.calf_command == "train":
        from device.schema import load_with_args

        vars(args).update(load_with_args(TRAIN_SCHEMA.table, args.config, args))
    validate(args)
    from pathlib import Path

    if args.calf_command == "train":
        from trainer.lab.calf.calf_training import CalfTrainConfig, train_calf

        out = Path(args.out)
        for seed in args.seeds:
            cfg = CalfTrainConfig(env=args.env, regime=args.regime, seed=seed, steps=args.steps,
                                  n_envs=args.n_envs, action_schedule_ms=args.action_schedule_ms,
                                  plan_length=args.plan_length, plan_credit=args.plan_credit,
                                  hyperparameters=parse_overrides(args.set),
                                  init_from=args.init_from)
            print(f"training {args.env} / {args.regime} / seed {seed}: {args.steps} steps",
                  flush=True)
            path = train_calf(cfg, out / f"seed{seed}", progress=not args.quiet,
                              checkpoint_every=args.checkpoint_every)
            print(f"  saved {path / 'model.json'}, {path / 'model.safetensors'} and "
                  f"{path / 'config.json'}", flush=True)
        print(f"trained {len(args.seeds)} run(s) in {out}; `pinfactory calf eval {out}` "
              "evaluates them")
        return 0

    from trainer.lab.calf.report import evaluate_tree

    root = Path(args.dir)
    if not root.is_dir():
        raise ValueError(f"dir={str(root)!r} is not a directory")
    modes = tuple(m for m in args.modes if args.rt_episodes > 0 or not m.startswith("rt-"))
    table = evaluate_tree(root, modes, args.episodes, args.rt_episodes, args.rt_max_steps,
                          args.transport, args.link, args.actions, args.trust_pickle)
    print(table)
    print()
    print(_runs_table(root, modes))
    print(f"wrote {root / 'eval_summary.json'} and eval.json in each run"
          + (" (real-time traces in each run's traces/)"
             if any(m.startswith("rt-") for m in modes) else ""))
    return 0


def _runs_table(root, modes: tuple[str, ...]) -> str:
    """Each run's figures per mode, from the eval.json files the evaluation wrote."""
    import json

    from trainer.lab.calf.report import find_runs

    rows = [f"{'run':<24}{'mode':<18}{'return':>9}{'success':>9}{'p50 ms':>9}{'p95 ms':>9}"
            f"{'episodes':>10}"]
    for run_dir in find_runs(root):
        recorded = json.loads((run_dir / "eval.json").read_text())["modes"]
        name = str(run_dir.relative_to(root)) if run_dir != root else run_dir.name
        for mode in (m for m in modes if m in recorded):
            r = recorded[mode]
            rows.append(f"{name:<24}{mode:<18}{r['return']:>9.1f}{100 * r['success']:>8.0f}%"
                        f"{_ms(r['latency_p50_ms']):>9}{_ms(r['latency_p95_ms']):>9}"
                        f"{r['episodes']:>10}")
    return "\n".join(rows)


def _ms(value: float | None) -> str:
    """A latency cell: "-" where no decision was timed."""
    return "-" if value is None else f"{value:.1f}"
