"""MiniConv pixel policies on real pages, distilled from the DOM teacher.

Runs ``pinfactory webhost train`` (`trainer.lab.web_students.pointing_distill`): the scripted
DOM-reading teacher labels BrowserEnv observations (the captured task area, 84x84 or ``--size``
through the device's area-filter preprocess) with where it clicks; a MiniConv encoder
(``miniconv-4`` or ``--preset``, one frame) with a spatial-softmax head is fitted to those points by
regression; the student then plays fresh episodes (seeds 10000..) in BrowserEnv, its clicks going
through HID like the teacher's. Prints the teacher's success on the training episodes and the
student's on the evaluation ones, and writes bench/results/webhost_distill_<task>.{json,md}.

    .venv/bin/python -m bench.webhost_distill [--task click-test] [--train 600] [--eval 100]
        [--epochs 40] [--size 84x84] [--decisions 1] [--modes 1] [--preset miniconv-4]
        [--save RUN]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

from bench.common import RESULTS, table, write_result

CLI = [sys.executable, "-m", "device.command_line"]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="click-test")
    p.add_argument("--train", default="600", help="teacher-labelled episodes")
    p.add_argument("--eval", default="100", help="evaluation episodes (fresh seeds)")
    p.add_argument("--epochs", default="40")
    p.add_argument("--lr", default="3e-3")
    p.add_argument("--size", default="84x84", help="observation HxW")
    p.add_argument("--decisions", default="1", help="clicks per episode at most")
    p.add_argument("--modes", default="1", help="the head's pointing modes")
    p.add_argument("--preset", default="miniconv-4")
    p.add_argument("--seed", default="0")
    p.add_argument("--save", metavar="RUN", help="keep the student run here (default: a "
                                                  "temporary directory)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        out = args.save or f"{scratch}/run"
        cmd = [*CLI, "webhost", "train", "--task", args.task, "--episodes", args.train,
               "--eval", args.eval, "--epochs", args.epochs, "--lr", args.lr,
               "--size", args.size, "--decisions", args.decisions, "--modes", args.modes,
               "--preset", args.preset, "--seed", args.seed, "--out", out]
        done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
        if done.returncode:
            sys.exit(f"webhost_distill: {' '.join(cmd[2:])} failed ({done.returncode})")
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    student = summary.get("student_success")
    rows = [[args.task, f"{summary['teacher_success']:.0%}",
             "-" if student is None else f"{student:.0%}", args.train,
             summary["labelled_clicks"], summary["collect_s"], summary["fit_s"]]]
    md = table(["task", "teacher success, training episodes (HID)",
                "MiniConv student success, fresh seeds (HID)", "train episodes",
                "labelled clicks", "collect s", "fit s"], rows)
    print(md)
    (RESULTS / f"webhost_distill_{args.task}.md").write_text(md + "\n")
    path = write_result(f"webhost_distill_{args.task}",
                        {"command": cmd[2:], "config": vars(args), **summary})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
