"""`pinfactory host`: run this machine's services from module packages (docs/host.md).

    pinfactory host start [--state-dir DIR] [--modules DIR] [--watch PATH] [--deploy FILE]
                          [--host H] [--port P] [--no-console]
    pinfactory host status [--state-dir DIR] [--json]
    pinfactory host stop [--state-dir DIR]
    pinfactory host check MODULE_DIR
"""

from __future__ import annotations

import argparse
import json
import sys

from trainer.commands.options import non_negative_int, port_number


def add_arguments(p: argparse.ArgumentParser) -> None:
    from trainer.services.host_daemon.control import DEFAULT_STATE

    sub = p.add_subparsers(dest="host_command", required=True)
    s = sub.add_parser("start", help="start the host daemon (services, routing, web console)")
    t = sub.add_parser("status", help="list the services: state, pid, restarts, log")
    q = sub.add_parser("stop", help="stop every service and the daemon")
    for x in (s, t, q):
        x.add_argument("--state-dir", default=str(DEFAULT_STATE),
                       help="the daemon's sockets, logs, metrics and deployments")
    s.add_argument("--modules", action="append", default=[],
                   help="another module library directory (repeatable)")
    s.add_argument("--watch", action="append", default=[],
                   help="a metrics file or directory the console also reads: JSON lines of "
                        "`pinfactory serve --metrics`, TensorBoard runs (repeatable)")
    s.add_argument("--deploy", help="a wiring JSON file to deploy at start")
    s.add_argument("--host", default="127.0.0.1", help="address of the web console")
    s.add_argument("--port", type=port_number, default=8765,
                   help="port of the web console; 0 for any free one")
    s.add_argument("--no-console", action="store_true", help="no web console")
    s.add_argument("--max-restarts", type=non_negative_int, default=5,
                   help="restarts of a failing service before it stays failed")
    t.add_argument("--json", action="store_true", help="the daemon's status as JSON")
    c = sub.add_parser("check", help="check a module package's info.json")
    c.add_argument("module_dir", help="directory holding info.json")


def run(args: argparse.Namespace) -> int:
    from trainer.services.host_daemon import control

    if args.host_command == "check":
        return _check(args)
    if args.host_command == "start":
        extra = [*sum((["--modules", m] for m in args.modules), []),
                 *sum((["--watch", w] for w in args.watch), []),
                 "--host", args.host, "--port", str(args.port),
                 "--max-restarts", str(args.max_restarts)]
        if args.deploy:
            extra += ["--deploy", args.deploy]
        if args.no_console:
            extra.append("--no-console")
        _check_libraries(args.modules)
        ready = control.start_daemon(args.state_dir, extra)
        print(json.dumps(ready), flush=True)
        where = f"console {ready['console']}?token={ready['token']}" if ready["console"] \
            else "no console"
        print(f"host daemon {ready['pid']} running: {where}; `pinfactory host status "
              f"--state-dir {args.state_dir}` lists its services", file=sys.stderr)
        return 0
    if args.host_command == "stop":
        pid = control.stop_daemon(args.state_dir)
        if pid and not _gone(pid):
            print(f"host daemon {pid} stopped with its services (it has exited; its pid stays "
                  "listed until its parent reaps it)")
        else:
            print(f"host daemon {pid} stopped with its services")
        return 0
    status = control.request(args.state_dir, "status")
    if args.json:
        print(json.dumps(status, indent=1))
        return 0
    print(f"{'service':<16}{'module':<17}{'kind':<13}{'state':<10}{'pid':>8}{'restarts':>10}"
          "  log")
    for s in status["services"]:
        print(f"{s['name']:<16}{s['module']:<17}{s['kind']:<13}{s['state']:<10}"
              f"{s['pid'] or '-':>8}{s['restarts']:>10}  {s['log']}")
    print(f"{len(status['services'])} services, daemon pid {status['pid']}, up "
          f"{status['uptime_s']:g} s")
    return 0


def _check_libraries(dirs: list[str]) -> None:
    from trainer.services.host_daemon.module_packages import library

    library(*dirs)  # a bad info.json is refused here, before any daemon starts


def _check(args: argparse.Namespace) -> int:
    from trainer.services.host_daemon.module_packages import ManifestError, load_info

    try:
        info = load_info(args.module_dir)
    except ManifestError as exc:
        for line in exc.errors:
            print(f"pinfactory host check: error: {line}", file=sys.stderr)
        return 2
    print(f"{info.path}: ok ({info.kind} {info.name} {info.version}, inputs "
          f"{', '.join(info.inputs) or 'none'}, outputs {', '.join(info.outputs) or 'none'})")
    return 0


def _gone(pid: int, timeout_s: float = 5.0) -> bool:
    """Whether ``pid`` leaves the process table within ``timeout_s``. `stop_daemon` returns
    once the daemon has exited, but until its parent (init, for a detached daemon) reaps it,
    ``ps`` and ``kill -0`` still see it."""
    import os
    import time

    end = time.monotonic() + timeout_s
    while True:
        try:  # a daemon this process started (`host start` in the same process): reap it
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:  # another user's process took the pid: ours is gone
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
