"""`pinfactory fileshost`: a real desktop file manager (PCManFM on Xvfb) as the host, via HID.

``fileshost run`` starts a host (Xvfb at ``--mode``, a private session bus with AT-SPI, the
host's HID driver, PCManFM in its sandbox over the scratch tree of ``--seed``), prints one
JSON ready line (display, mode, task, instruction, tree, the gadget's HID nodes, the
processes) and serves until Ctrl-C, then stops everything and removes the tree. A device
attaches with ``[capture] type = "x11"`` on the display and its HID sink on the nodes.
``fileshost play`` plays episodes with the privileged teacher (tree + AT-SPI layout) through
FilesEnv (HID only), or with ``--device`` through `pinfactory device run` (one run per
decision), and prints the success rate. ``fileshost train`` records the teacher's
demonstrations (screens and actions) for distilling a pixel student. See docs/fileshost.md.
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

TASK_HELP = ("select-file, select-type, open-folder, delete-file, copy-file, move-file, "
             "move-type, rename-file, create-folder, make-and-move")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="fileshost_command", required=True)
    r = sub.add_parser("run", help="start a host, print its ready line, serve until Ctrl-C")
    _host_options(r)
    r.add_argument("--seed", type=non_negative_int, default=0,
                   help="the seed of the scratch tree and the task's episode")
    r.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (0: until Ctrl-C)")
    pl = sub.add_parser("play", help="play episodes with the privileged teacher via HID")
    _host_options(pl)
    pl.add_argument("--episodes", type=positive_int, default=10, help="episodes to play")
    pl.add_argument("--seed", type=non_negative_int, default=0, help="seed of the first episode")
    pl.add_argument("--max-steps", type=int_range(1, 1000), default=30,
                    help="steps (decisions) per episode at most")
    pl.add_argument("--device", action="store_true",
                    help="play through `pinfactory device run` (pointer-only tasks)")
    t = sub.add_parser("train", help="record the teacher's demonstrations (screens, actions) "
                                     "for distilling a pixel student")
    _host_options(t)
    t.add_argument("--out", required=True, help="the folder to write")
    t.add_argument("--force", action="store_true", help="write over an earlier --out")
    t.add_argument("--episodes", type=int_range(1, 100_000), default=50,
                   help="teacher episodes (seeds 0..N-1)")
    t.add_argument("--max-steps", type=int_range(1, 1000), default=30)


def _host_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="select-file", help=f"the file task ({TASK_HELP})")
    p.add_argument("--display", default=None,
                   help="X display to start Xvfb on, e.g. :99 (default: a free one)")
    p.add_argument("--mode", default="640x480x24", help="screen mode WIDTHxHEIGHT[xDEPTH]")


def _host(args: argparse.Namespace):
    from trainer.hosts.fileshost.files_host import FilesHost

    return FilesHost(args.task, mode=args.mode, display=args.display)


def run(args: argparse.Namespace) -> int:
    stop_on_sigterm()
    if args.fileshost_command == "run":
        return _run(args)
    if args.fileshost_command == "train":
        return _train(args)
    return _play(args)


def _run(args: argparse.Namespace) -> int:
    if args.seconds < 0:
        raise ValueError(f"--seconds {args.seconds}: must be >= 0")
    host = _host(args)
    with host:
        host.new_episode(args.seed)
        display = host.display
        hold_host(host, args.seconds)
    print(json.dumps({"event": "stopped", "display": display}), flush=True)
    return 0


def _play(args: argparse.Namespace) -> int:
    import tempfile
    from pathlib import Path

    from trainer.hosts.fileshost.files_env import FilesEnv
    from trainer.hosts.fileshost.files_teacher import FilesTeacher, play_files_episode

    host = _host(args)
    wins, steps, t0 = 0, 0, time.monotonic()
    with host:
        env = FilesEnv(host=host, max_steps=args.max_steps)
        teacher = FilesTeacher(env)
        try:
            if args.device:
                from trainer.hosts.fileshost.device_play import (
                    TeacherHandler,
                    TeacherServer,
                    play_files_device,
                    write_device_config,
                )

                with TeacherServer(TeacherHandler(teacher)) as server, \
                        tempfile.TemporaryDirectory() as tmp:
                    cfg = write_device_config(env, server.port, Path(tmp) / "device.toml")
                    for i in range(args.episodes):
                        won, n, _ = play_files_device(env, teacher, cfg, args.seed + i,
                                                args.max_steps)
                        wins += won
                        steps += n
                        print(f"episode {i + 1}/{args.episodes}: {'won' if won else 'lost'} "
                              f"in {n} decisions", file=sys.stderr, flush=True)
            else:
                for i in range(args.episodes):
                    ret, n, info = play_files_episode(env, teacher, seed=args.seed + i)
                    wins += ret > 0
                    steps += n
                    print(f"episode {i + 1}/{args.episodes}: return {ret:+.0f} in {n} steps "
                          f"({info['instruction']})", file=sys.stderr, flush=True)
        finally:
            env.close()
        dt = time.monotonic() - t0
    print(json.dumps({"task": args.task, "policy": "teacher", "device": args.device,
                      "episodes": args.episodes, "success_rate": wins / args.episodes,
                      "steps": steps, "steps_per_s": round(steps / dt, 2)}), flush=True)
    return 0


def _train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from trainer.hosts.fileshost.demos import record_demos

    refuse_earlier_output(args.out, args.force)
    host = _host(args)
    with host:
        summary = record_demos(host, Path(args.out), args.episodes, args.max_steps,
                               log=lambda text: print(text, file=sys.stderr, flush=True))
    print(json.dumps(summary), flush=True)
    return 0
