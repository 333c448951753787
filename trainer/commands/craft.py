"""`pinfactory craft`: ENV-CRAFT environments (thesis chapter 6), generated, validated, rolled
out and studied.

    pinfactory craft generate --family tetris --count 1000 --out craft/tetris --seed 0
    pinfactory craft generate --generator codegen --endpoint http://127.0.0.1:8080 \\
        --model qwen2.5-coder --count 20 --out craft/code --seed 0
    pinfactory craft validate craft/tetris --workers 2
    pinfactory craft rollouts craft/tetris --transitions 1000
    pinfactory craft study craft/tetris --out craft/study

``generate`` writes one candidate folder per variant (``OUT/<id>/candidate.json``, and
``env.py`` for generated code). ``validate DIR`` runs the pipeline's stages on every candidate
in sandboxed subprocesses (in this process's sandbox with one worker, on a local Ray runtime
with more, or on a Ray cluster by ``--ray-address``), prints the stage table and writes
``DIR/validation.json``. ``rollouts DIR`` records privileged rollouts of the accepted
candidates under ``DIR/rollouts/<id>/``. ``study`` is the diversity-generalisation study.
docs/craft.md has the stages, thresholds and formats.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any

from device.options import positive_float
from trainer.commands.options import non_negative_int, positive_int

GENERATORS = ("family", "codegen")
DEFAULT_FAMILY = "tetris"
STUDY_MODULE = "trainer.commands.craft_study"


def stage_list(text: str) -> tuple[str, ...]:
    """``"load,api"`` -> ("load", "api"), each a pipeline stage."""
    from trainer.lab.craft.validation import STAGES

    names = tuple(s.strip() for s in text.split(",") if s.strip())
    for s in names:
        if s not in STAGES:
            raise argparse.ArgumentTypeError(f"stage {s!r} is unknown; the stages are "
                                             f"{','.join(STAGES)}")
    if not names:
        raise argparse.ArgumentTypeError("no stages given")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``generate``, ``validate``, ``rollouts`` and ``study``."""
    sub = parser.add_subparsers(dest="craft_command", required=True)

    g = sub.add_parser("generate", help="write candidate environments: a procedural family's "
                                        "variants, or code from a chat model")
    g.add_argument("--generator", choices=GENERATORS, default="family",
                   help="family: sample a procedural family's parameters; codegen: the "
                        "idea -> brief -> code -> test-and-repair loop against a chat endpoint")
    g.add_argument("--family", default=DEFAULT_FAMILY,
                   help="with --generator family: the family (tetris, catcher, maze)")
    g.add_argument("--count", type=positive_int, required=True, help="candidates to write")
    g.add_argument("--out", required=True, help="output directory (one folder per candidate)")
    g.add_argument("--seed", type=non_negative_int, default=0,
                   help="variant i's parameters come from a generator seeded with (seed, i)")
    g.add_argument("--force", action="store_true",
                   help="write over candidates already in --out")
    g.add_argument("--endpoint", help="with codegen: an OpenAI-compatible chat endpoint "
                                      "(http://127.0.0.1:8080 for llama.cpp, "
                                      "http://127.0.0.1:11434/v1 for Ollama)")
    g.add_argument("--model", help="with codegen: the model name the endpoint serves")
    g.add_argument("--repairs", type=non_negative_int, default=3,
                   help="with codegen: repair attempts per candidate that fails its tests")
    g.add_argument("--api-key-env", metavar="VAR",
                   help="with codegen: the environment variable holding the endpoint's key")

    v = sub.add_parser("validate", help="run the validation stages on a folder of "
                                        "candidates; print the stage table, write "
                                        "DIR/validation.json")
    v.add_argument("dir", metavar="DIR", help="a folder of candidate folders")
    v.add_argument("--workers", type=positive_int, default=1,
                   help="1: in this process, one candidate after another; more: that many Ray "
                        "workers on a local Ray runtime")
    v.add_argument("--ray-address", metavar="ADDRESS",
                   help="run on this Ray cluster (auto, ray://HOST:10001, HOST:6379) with "
                        "--workers actors; the nodes must see DIR at the same path")
    v.add_argument("--stages", type=stage_list, default=None,
                   help="comma-separated stages to run (default: all: load,api,invariants,"
                        "determinism,random_agent,privileged)")
    v.add_argument("--stage-wall-s", type=positive_float, default=30.0,
                   help="wall-time limit of one stage of one candidate")
    v.add_argument("--cpu-s", type=positive_float, default=120.0,
                   help="CPU-time limit of one candidate, all stages")
    v.add_argument("--memory-mb", type=positive_int, default=1024,
                   help="address space a candidate may add to the sandbox's")
    v.add_argument("--quiet", action="store_true", help="no progress lines")

    r = sub.add_parser("rollouts", help="record privileged rollouts of the accepted "
                                        "candidates (DIR/validation.json)")
    r.add_argument("dir", metavar="DIR", help="a validated folder of candidates")
    r.add_argument("--transitions", type=positive_int, required=True,
                   help="transitions per candidate")
    r.add_argument("--out", help="output folder (default: DIR/rollouts); one rollout folder "
                                 "per candidate id")
    r.add_argument("--seed", type=non_negative_int, default=None,
                   help="first episode's seed (default: each candidate's own seed)")
    r.add_argument("--force", action="store_true", help="write over earlier rollouts")
    r.add_argument("--trust-code", action="store_true",
                   help="also record code candidates: their env.py runs in this process, "
                        "outside the sandbox (only code you have read)")

    s = sub.add_parser("study", help="the diversity-generalisation study (k-fold over a "
                                     "family's variants)")
    try:
        study = importlib.import_module(STUDY_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name != STUDY_MODULE:
            raise
        s.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        s.set_defaults(_study_missing=True)
    else:
        study.add_arguments(s)


def run(args: argparse.Namespace) -> int:
    """Run the ``craft`` subcommand given; returns the exit status."""
    if args.craft_command == "generate":
        return _generate(args)
    if args.craft_command == "validate":
        return _validate(args)
    if args.craft_command == "rollouts":
        return _rollouts(args)
    if getattr(args, "_study_missing", False):
        raise RuntimeError(f"craft study needs {STUDY_MODULE}, which is not installed here")
    return int(importlib.import_module(STUDY_MODULE).run(args) or 0)


def _generate(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.generator == "family":
        from trainer.lab.craft.candidates import write_family_candidates

        for name in ("endpoint", "model", "api_key_env"):
            if getattr(args, name):
                raise ValueError(f"--{name.replace('_', '-')} is for --generator codegen")
        folders = write_family_candidates(args.family, args.count, out, args.seed,
                                          overwrite=args.force)
        print(f"wrote {len(folders)} {args.family} candidates to {out} (seed {args.seed}); "
              f"next: pinfactory craft validate {out}")
        return 0
    if not args.endpoint or not args.model:
        raise ValueError("--generator codegen needs --endpoint URL and --model NAME")
    from trainer.lab.craft.codegen import generate_from_endpoint

    doc = generate_from_endpoint(args.endpoint, args.model, args.count, out, args.seed,
                                 repairs=args.repairs, api_key_env=args.api_key_env)
    rows = doc.get("stages") or []
    if rows:
        print(f"{'stage':<22}{'input':>8}{'output':>8}")
        for row in rows:
            print(f"{str(row.get('stage')):<22}{str(row.get('input', '-')):>8}"
                  f"{str(row.get('output', '-')):>8}")
    print(f"wrote code candidates to {out} from {args.model} at {args.endpoint}; next: "
          f"pinfactory craft validate {out}")
    return 0


def _validate(args: argparse.Namespace) -> int:
    from trainer.lab.craft.candidates import candidate_folders
    from trainer.lab.craft.parallel import validate_many
    from trainer.lab.craft.sandbox import Limits
    from trainer.lab.craft.validation import (
        STAGES,
        check_stages,
        format_stage_table,
        write_validation,
    )
    from trainer.library.progress import ProgressBar

    directory = Path(args.dir)
    folders = candidate_folders(directory)
    limits = Limits(stage_wall_s=args.stage_wall_s, cpu_s=args.cpu_s, memory_mb=args.memory_mb)
    stages = check_stages(args.stages or STAGES)
    backend = "ray" if args.workers > 1 or args.ray_address else "local"
    where = (f"the Ray cluster at {args.ray_address}" if args.ray_address else
             f"a local Ray runtime, {args.workers} workers" if backend == "ray" else
             "this process")
    print(f"validating {len(folders)} candidates of {directory} in {where}", file=sys.stderr,
          flush=True)
    with ProgressBar(len(folders), "validating", "candidate", enabled=not args.quiet) as bar:
        batch = validate_many(folders, limits=limits, stages=stages, backend=backend,
                              workers=args.workers, ray_address=args.ray_address,
                              progress=lambda done, total: bar.update_to(done))
    print(format_stage_table(batch.verdicts, stages))
    path = write_validation(directory, batch.verdicts, stages, limits)
    kept = sum(v.accepted for v in batch.verdicts)
    print(f"validated {len(folders)} candidates in {batch.wall_s:.1f} s "
          f"({1000 * batch.wall_s / len(folders):.0f} ms each); {kept} accepted; wrote {path}")
    return 0


def _rollouts(args: argparse.Namespace) -> int:
    from trainer.lab.craft.candidates import candidate_factories, read_candidate
    from trainer.lab.craft.privileged_rollouts import (
        MANIFEST,
        TENSORS,
        record_rollouts,
        save_rollouts,
    )
    from trainer.lab.craft.validation import accepted_ids

    directory = Path(args.dir)
    ids = accepted_ids(directory)
    if not ids:
        raise ValueError(f"{directory}/validation.json accepts no candidates; nothing to record")
    out = Path(args.out) if args.out else directory / "rollouts"
    cands = [read_candidate(directory / i) for i in ids]
    code = [c.id for c in cands if c.source == "code"]
    if code and not args.trust_code:
        raise ValueError(f"{len(code)} accepted candidates are code ({code[0]}, ...): their "
                         "rollouts run env.py in this process, outside the sandbox; pass "
                         "--trust-code once you have read it")
    for c in cands:
        target = out / c.id
        if (target / MANIFEST).exists():
            if not args.force:
                raise FileExistsError(f"{target / MANIFEST} exists; pass --force to record "
                                      "again")
            for name in (MANIFEST, TENSORS):
                (target / name).unlink(missing_ok=True)
    start = time.monotonic()
    total = 0
    for i, c in enumerate(cands):
        make_env, make_policy = candidate_factories(c)
        if make_policy is None:
            raise ValueError(f"candidate {c.id}: has no privileged agent to record")
        seed = c.seed if args.seed is None else args.seed
        env = make_env()
        t = record_rollouts(env, make_policy(), args.transitions, seed)
        meta: dict[str, Any] = {"id": c.id, "source": c.source, "family": c.family,
                                "params": c.params, "seed": seed, "policy": "privileged"}
        save_rollouts(out / c.id, t, meta)
        total += len(t)
        if hasattr(env, "close"):
            env.close()
        if (i + 1) % max(1, len(cands) // 10) == 0 or i + 1 == len(cands):
            print(f"  {i + 1}/{len(cands)} candidates ({time.monotonic() - start:.0f} s)",
                  file=sys.stderr, flush=True)
    print(f"recorded {total} privileged transitions of {len(cands)} candidates in "
          f"{time.monotonic() - start:.1f} s; wrote {out}/<id>/")
    return 0
