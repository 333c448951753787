"""`pinfactory webhost`: a real host computer (Xvfb + Chromium + MiniWoB++), played via HID.

``webhost run`` starts a host (Xvfb at ``--mode``, the task server, Chromium showing
``--task``, the host's HID driver), prints one JSON ready line (display, mode, task URL, the
gadget's HID nodes, the page's screen origin, the processes) and serves until Ctrl-C, then
stops everything. A device attaches with ``[capture] type = "x11"`` on the display and its HID
sink on the nodes. ``webhost play`` plays episodes with the scripted DOM-reading policy
through BrowserEnv (HID only) and prints the success rate. ``webhost train`` distills a
MiniConv pointing student from that policy and saves it as a run that ``export`` and ``serve``
take. See docs/webhost.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from trainer.commands.options import (
    hold_host,
    int_range,
    non_negative_int,
    positive_int,
    refuse_earlier_output,
    stop_on_sigterm,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="webhost_command", required=True)
    r = sub.add_parser("run", help="start a host, print its ready line, serve until Ctrl-C")
    _host_options(r)
    r.add_argument("--episode", action="store_true",
                   help="start an episode on the page once the host is up")
    r.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (0: until Ctrl-C)")
    pl = sub.add_parser("play", help="play episodes with the scripted DOM policy via HID")
    _host_options(pl)
    pl.add_argument("--policy", default="scripted", choices=("scripted",),
                    help="the policy (the DOM-reading teacher)")
    pl.add_argument("--episodes", type=positive_int, default=10, help="episodes to play")
    pl.add_argument("--action", default="absolute", choices=("absolute", "nudge"),
                    help="BrowserEnv's action kind")
    pl.add_argument("--max-steps", type=positive_int, default=40, help="steps per episode")
    pl.add_argument("--seed", type=non_negative_int, default=0, help="seed of the first episode")
    t = sub.add_parser("train", help="distill a MiniConv pointing student from the DOM policy")
    _host_options(t)
    t.add_argument("--out", required=True, help="the run directory to write")
    t.add_argument("--force", action="store_true", help="write over an earlier run in --out")
    t.add_argument("--episodes", type=int_range(1, 100_000), default=600,
                   help="teacher-labelled training episodes (seeds 0..N-1)")
    t.add_argument("--eval", type=int_range(0, 100_000), default=100,
                   help="evaluation episodes on fresh seeds from 10000 (0: none)")
    t.add_argument("--epochs", type=int_range(1, 10_000), default=40)
    t.add_argument("--lr", type=float, default=3e-3, help="Adam's learning rate")
    t.add_argument("--size", default="84x84",
                   help="observation HxW (the task area resized by the area filter)")
    t.add_argument("--decisions", type=int_range(1, 20), default=1,
                   help="clicks per episode at most (2 for click-collapsible)")
    t.add_argument("--modes", type=int_range(1, 8), default=1,
                   help="the head's pointing modes, gated by the whole map (2 where the "
                        "page's state decides between visible targets)")
    t.add_argument("--preset", default="miniconv-4", help="the encoder (a MiniConv preset)")
    t.add_argument("--seed", type=non_negative_int, default=0, help="torch's seed")
    t.add_argument("--augment", metavar="LIST", nargs="?", const="default",
                   help="fit on the captures with a capture chain's colour drawn afresh each "
                        "epoch: 'default' (range, gamma, gain) or a comma-separated list")


def _host_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="click-test", help="MiniWoB++ task name")
    p.add_argument("--display", default=None,
                   help="X display to start Xvfb on, e.g. :99 (default: a free one)")
    p.add_argument("--mode", default="1280x720x24", help="screen mode WIDTHxHEIGHT[xDEPTH]")
    p.add_argument("--timeout", type=float, default=5.0,
                   help="seconds the page may take to answer before it counts as stale")


def _host(args: argparse.Namespace):
    from trainer.hosts.webhost.web_host import WebHost

    if not 0.5 <= args.timeout <= 120:
        raise ValueError(f"--timeout {args.timeout}: out of range 0.5..120 seconds")
    return WebHost(args.task, mode=args.mode, display=args.display, timeout_s=args.timeout)


def run(args: argparse.Namespace) -> int:
    stop_on_sigterm()
    if args.webhost_command == "run":
        return _run(args)
    if args.webhost_command == "train":
        return _train(args)
    return _play(args)


def _run(args: argparse.Namespace) -> int:
    if args.seconds < 0:
        raise ValueError(f"--seconds {args.seconds}: must be >= 0")
    host = _host(args)
    with host:
        if args.episode:
            host.browser.call(host.page.start_episode, None)
        display = host.display
        hold_host(host, args.seconds)
    print(json.dumps({"event": "stopped", "display": display}), flush=True)
    return 0


def _play(args: argparse.Namespace) -> int:
    from trainer.hosts.webhost.browser_env import BrowserEnv
    from trainer.hosts.webhost.scripted import PLANNED_TASKS, ScriptedPolicy, play_episode

    host = _host(args)
    with host:
        env = BrowserEnv(host=host, action=args.action, text=True, max_steps=args.max_steps)
        policy = ScriptedPolicy(env)
        wins, steps, t0 = 0, 0, time.monotonic()
        for i in range(args.episodes):
            ret, n, info = play_episode(env, policy, seed=args.seed + i)
            wins += ret > 0
            steps += n
            print(f"episode {i + 1}/{args.episodes}: return {ret:+.3f} in {n} steps",
                  file=sys.stderr, flush=True)
            if policy.lost_steps == n:
                print(f"warning: the scripted policy found no target on {args.task}'s page: "
                      f"{n} no-op steps (it has plans for {', '.join(PLANNED_TASKS)}; others "
                      "get a guess: the instruction's quoted text, else a button)",
                      file=sys.stderr, flush=True)
        env.close()
        dt = time.monotonic() - t0
    print(json.dumps({"task": args.task, "policy": args.policy, "action": args.action,
                      "episodes": args.episodes, "success_rate": wins / args.episodes,
                      "steps": steps, "steps_per_s": round(steps / dt, 2)}), flush=True)
    return 0


def _train(args: argparse.Namespace) -> int:
    from trainer.lab.web_students.pointing_distill import (
        WebDistillConfig,
        distill_env,
        parse_size,
        train_student,
    )

    # every setting is checked before a browser starts or a file is written
    cfg = WebDistillConfig(task=args.task, episodes=args.episodes, eval_episodes=args.eval,
                           epochs=args.epochs, lr=args.lr, size=parse_size(args.size),
                           decisions=args.decisions, modes=args.modes, preset=args.preset,
                           seed=args.seed, augment=args.augment)
    refuse_earlier_output(args.out, args.force)
    host = _host(args)
    with host:
        env = distill_env(host, cfg)
        try:
            summary = train_student(env, cfg, args.out,
                                    log=lambda text: print(text, file=sys.stderr, flush=True))
        finally:
            env.close()
    print(json.dumps({k: v for k, v in summary.items() if k != "config"}), flush=True)
    return 0
