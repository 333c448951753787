"""`pinfactory graph`: run policy graphs and read their call traces.

    pinfactory graph example [--out DIR] [--force]
    pinfactory graph trace FILE [--png OUT]
    pinfactory graph run CONFIG [--mode local|split] [--episodes N] [--seed S] [--trace OUT]
    pinfactory graph synth --env ID --out DIR [--teacher PATH | --teacher-from ppo|expert]
        [--k auto|2..6] [--steps N] [--seed S] [--horizon H] [--condition NAME] ...
"""

from __future__ import annotations

import argparse
from pathlib import Path

from trainer.commands.options import (
    add_trust_pickle,
    non_negative_int,
    not_text,
    positive_int,
    refuse_overwrite,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="graph_command", required=True)
    x = sub.add_parser("example", help="write a ready-made CartPole graph.toml (rule units)")
    x.add_argument("--out", default=".", help="directory for graph.toml")
    x.add_argument("--force", action="store_true", help="replace a graph.toml there")
    t = sub.add_parser("trace", help="print a call trace's call sequences; optionally plot it")
    t.add_argument("file", help="JSON-lines call trace")
    t.add_argument("--png", help="write a timeline of the active unit per step here")
    t.add_argument("--max-calls", type=positive_int, default=40, help="calls shown per episode")
    r = sub.add_parser("run", help="run a graph config locally or split across device/desktop")
    r.add_argument("config", help="graph TOML config (needs an [env] id)")
    r.add_argument("--mode", choices=("local", "split"), default="local",
                   help="split: desktop units in a server process behind the emulated link")
    r.add_argument("--episodes", type=positive_int, default=5, help="episodes to run")
    r.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of the first episode (then seed + 1, ...)")
    r.add_argument("--trace", help="write the call trace here (JSON lines)")
    add_trust_pickle(r, "let sb3 units load an SB3 .zip with no .json + .safetensors beside "
                        "it")
    _add_synth(sub)


def _k_choice(text: str) -> int | str:
    """``auto`` or an integer K in 2..6."""
    from trainer.lab.synthesis.regimes import K_RANGE

    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto' or an integer") from None
    if not K_RANGE[0] <= value <= K_RANGE[1]:
        raise argparse.ArgumentTypeError(
            f"{value} is outside the allowed range [{K_RANGE[0]}, {K_RANGE[1]}] (or 'auto')")
    return value


def _add_synth(sub: argparse._SubParsersAction) -> None:
    from trainer.lab.synthesis.baselines import CONDITIONS, SPECIALIST_DATA

    s = sub.add_parser("synth", help="synthesise a graph from a teacher's saliency regimes "
                                     "(thesis section 5.6)")
    s.add_argument("--env", required=True, help="MiniGrid id (discrete actions, 7x7x3 view) "
                   "or a task's short name (minigrid-doorkey, doorkey, ...)")
    s.add_argument("--out", required=True, help="run directory (resumed when it exists)")
    s.add_argument("--teacher", help="a saved PPO teacher (its .json + .safetensors, or a "
                   "name.zip whose name.json is beside it); default: train one")
    add_trust_pickle(s, "let --teacher be an SB3 .zip alone")
    s.add_argument("--k", type=_k_choice, default="auto",
                   help="specialists: 'auto' (silhouette over 2..6) or an integer in 2..6")
    s.add_argument("--steps", type=positive_int, default=200_000,
                   help="teacher PPO steps (when no --teacher)")
    s.add_argument("--curriculum", default="",
                   help="comma-separated easier MiniGrid ids the teacher trains on first "
                        "(the --steps budget is split equally, --env last)")
    s.add_argument("--teacher-from", choices=("ppo", "expert"), default="ppo",
                   help="ppo: PPO from reward; expert: DAgger (--steps environment steps) "
                        "from a planner that reads the full grid")
    s.add_argument("--expert", choices=("explore", "omniscient"), default="explore",
                   help="the expert's view: cells seen this episode, or the whole grid")
    s.add_argument("--dagger-iterations", type=positive_int, default=6,
                   help="DAgger iterations (with --teacher-from expert)")
    s.add_argument("--expert-ppo-steps", type=non_negative_int, default=0,
                   help="PPO steps after DAgger (with --teacher-from expert)")
    s.add_argument("--seed", type=non_negative_int, default=0, help="seed of every stage")
    s.add_argument("--horizon", type=positive_int, default=10,
                   help="commitment horizon H: each specialist call lasts H steps")
    s.add_argument("--condition", choices=tuple(CONDITIONS), default="saliency",
                   help="how regimes are derived (baselines of thesis Table 5.4)")
    s.add_argument("--specialist-data", choices=SPECIALIST_DATA, default="regimes",
                   help="what each specialist is distilled on: its regime's frames, or the "
                        "frames the pretrained router's H-step calls run it on")
    s.add_argument("--no-pretrain-values", dest="pretrain_values", action="store_false",
                   help="leave the units' value heads untrained before fine-tuning")
    s.add_argument("--load-balance", type=float, default=0.01,
                   help="coefficient of the router's load-balancing penalty in fine-tuning")
    s.add_argument("--rollout-steps", type=positive_int, default=20_000,
                   help="teacher steps recorded for saliency and distillation")
    s.add_argument("--finetune-steps", type=non_negative_int, default=50_000,
                   help="PPO fine-tuning steps of the whole graph")
    s.add_argument("--distill-updates", type=positive_int, default=1500,
                   help="minibatch updates of specialist and router pretraining")
    s.add_argument("--mask-episodes", type=non_negative_int, default=20,
                   help="held-out episodes per masking mode (0: skip the validation)")
    s.add_argument("--eval-episodes", type=positive_int, default=50,
                   help="episodes the written graph is evaluated (and traced) on")


def run(args: argparse.Namespace) -> int:
    if args.graph_command == "example":
        return _example(args)
    if args.graph_command == "trace":
        return _trace(args)
    if args.graph_command == "synth":
        return _synth(args)
    return _run(args)


def _synth(args: argparse.Namespace) -> int:
    from trainer.lab.calf.calf_envs import calf_task_ids
    from trainer.lab.synthesis.pipeline import SynthConfig, synthesise
    from trainer.library.task_names import gym_id

    calf = calf_task_ids()
    cfg = SynthConfig(env=gym_id(args.env, calf), out=args.out, teacher=args.teacher, k=args.k,
                      curriculum=tuple(gym_id(x, calf) for x in args.curriculum.split(",") if x),
                      teacher_from=args.teacher_from, expert=args.expert,
                      dagger_iterations=args.dagger_iterations,
                      expert_ppo_steps=args.expert_ppo_steps,
                      teacher_steps=args.steps, rollout_steps=args.rollout_steps,
                      finetune_steps=args.finetune_steps, horizon=args.horizon, seed=args.seed,
                      condition=args.condition, mask_episodes=args.mask_episodes,
                      eval_episodes=args.eval_episodes, distill_updates=args.distill_updates,
                      specialist_data=args.specialist_data,
                      pretrain_values=args.pretrain_values, load_balance=args.load_balance,
                      trust_pickle=args.trust_pickle)
    run = synthesise(cfg)
    times = ", ".join(f"{name} {sec:.0f} s" for name, sec in run.times.items() if sec > 0)
    ev = run.json("eval.json")
    print(f"stage times: {times or 'all stages were already done'}")
    print(f"wrote {run.path('graph.toml')}: router + {run.k()} specialist(s) "
          f"({cfg.condition}), success {ev['success_pct']:.1f}% over {ev['episodes']} episodes "
          f"(teacher {ev['teacher_success_pct']:.1f}%); run it with "
          f"`pinfactory graph run {run.path('graph.toml')}`")
    return 0


def _example(args: argparse.Namespace) -> int:
    from trainer.library.graph.example import write_example

    refuse_overwrite(Path(args.out) / "graph.toml", args.force)
    path = write_example(args.out)
    print(f"wrote {path}: a CartPole graph of rule units (no model to train); run it with "
          f"`pinfactory graph run {path}`")
    return 0


def _trace(args: argparse.Namespace) -> int:
    from trainer.library.graph.call_trace import format_trace, plot_timeline, read_trace

    try:
        events = read_trace(args.file)
    except UnicodeDecodeError as exc:  # a binary file given by mistake
        raise not_text(args.file, "a JSON-lines call trace (graph run --trace)", exc) from None
    print(format_trace(events, max_calls=args.max_calls))
    if args.png:
        title = f"active unit per step: {args.file}"
        print(f"timeline: {plot_timeline(events, args.png, title=title)}")
    return 0


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from trainer.library.graph.call_trace import TraceWriter
    from trainer.library.graph.deploy import deploy
    from trainer.library.graph.graph_config import load_config

    try:
        cfg = load_config(args.config)
    except UnicodeDecodeError as exc:  # a binary file given by mistake
        raise not_text(args.config, "a graph TOML config", exc) from None
    env_id = cfg.env.get("id")
    if not env_id:
        raise ValueError(f"{args.config}: [env] id is missing (needed by graph run)")
    from trainer.lab.calf.calf_envs import calf_task_ids
    from trainer.library.task_names import gym_id

    env_id = gym_id(env_id, calf_task_ids())  # a short task name as well as a Gymnasium id
    import gymnasium as gym

    if str(env_id).startswith("MiniGrid"):
        import minigrid  # noqa: F401  (registers the environments)
    try:
        env = gym.make(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"{args.config}: [env] id = {env_id!r}: {exc}") from None
    if cfg.env.get("image_only"):
        from minigrid.wrappers import ImgObsWrapper

        env = ImgObsWrapper(env)
    from trainer.library.graph.build import check_fits

    for spec in cfg.spec.units.values():
        check_fits(spec, cfg.base_dir, env, str(env_id), trust_pickle=args.trust_pickle)
    with TraceWriter(args.trace, keep=False, max_bytes=None) as trace, \
            deploy(cfg, args.config, mode=args.mode, trace=trace, seed=args.seed,
                   trust_pickle=args.trust_pickle) as dep:
        lat: list[float] = []
        for ep in range(args.episodes):
            res = dep.graph.run_episode(env, seed=args.seed + ep)
            lat += res.latencies_s
            print(f"episode {ep}: return {res.ret:.2f}, {res.steps} steps, "
                  f"{res.fallbacks} fallbacks, {res.held_steps} held steps", flush=True)
        ms = 1e3 * np.asarray(lat)
        print(f"decision latency p50 {np.percentile(ms, 50):.1f} ms, "
              f"p95 {np.percentile(ms, 95):.1f} ms over {ms.size} decisions")
    env.close()
    if args.trace:
        print(f"call trace: {args.trace} (`pinfactory graph trace {args.trace}` prints it)")
    return 0
