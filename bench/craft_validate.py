"""Validating ENV-CRAFT Tetris variants: in this process (1 worker) vs Ray (2 workers).

Generates ``--count`` Tetris variants (``pinfactory craft generate --family tetris``, seed
``--seed``) into a scratch folder, validates them with every stage on a local Ray runtime
with ``--workers`` workers (the issue's target: 1,000 variants in <= 15 min on this 2-core
machine) and in this process with one sandbox server (the first ``--local-count`` of them),
and checks that both give identical verdicts. Prints a table (wall time, Ray's start-up,
wall ms per candidate, worker CPU ms per candidate, the load average around each run, since
the 2 cores are shared) and the stage table; writes ``bench/results/craft_validate.json`` and
``.md``.

    .venv/bin/python -m bench.craft_validate                      # 1000 variants, ~20-30 min
    .venv/bin/python -m bench.craft_validate --count 40           # a quick look
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import RESULTS, table, write_result
from trainer.lab.craft.candidates import write_family_candidates
from trainer.lab.craft.parallel import ValidationBatch, validate_many
from trainer.lab.craft.validation import (
    PRIVILEGED_EPISODES,
    RANDOM_EPISODES,
    format_stage_table,
    stage_counts,
)

TARGET_S = 15 * 60


def _run(name: str, folders: list[Path], **kw: Any) -> tuple[ValidationBatch, dict[str, Any]]:
    load0 = os.getloadavg()
    last = [time.monotonic()]

    def progress(done: int, total: int) -> None:
        if time.monotonic() - last[0] > 30 or done == total:
            last[0] = time.monotonic()
            print(f"  {name}: {done}/{total}", file=sys.stderr, flush=True)

    batch = validate_many(folders, progress=progress, **kw)
    load1 = os.getloadavg()
    n = len(folders)
    row = {"backend": name, "workers": batch.workers, "candidates": n,
           "wall_s": round(batch.wall_s, 1), "setup_s": round(batch.setup_s, 1),
           "wall_ms_per_candidate": round(1000 * batch.wall_s / n, 1),
           "cpu_ms_per_candidate": round(1000 * statistics.fmean(batch.cpu_s), 1),
           "cpu_ms_max": round(1000 * max(batch.cpu_s), 1),
           "accepted": sum(v.accepted for v in batch.verdicts),
           "load_before": [round(x, 2) for x in load0],
           "load_after": [round(x, 2) for x in load1]}
    return batch, row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1000, help="Tetris variants")
    ap.add_argument("--seed", type=int, default=0, help="generator seed")
    ap.add_argument("--workers", type=int, default=2, help="Ray workers")
    ap.add_argument("--local-count", type=int, default=None,
                    help="variants the in-process run validates (default: all; 0: skip it)")
    ap.add_argument("--dir", help="keep the candidates here (default: a scratch folder)")
    args = ap.parse_args(argv)
    local_n = args.count if args.local_count is None else min(args.local_count, args.count)
    with tempfile.TemporaryDirectory(prefix="craft_validate_") as scratch:
        out = Path(args.dir) if args.dir else Path(scratch)
        t0 = time.monotonic()
        folders = write_family_candidates("tetris", args.count, out, args.seed, overwrite=True)
        gen_s = time.monotonic() - t0
        print(f"generated {len(folders)} variants in {gen_s:.1f} s", file=sys.stderr)
        ray_batch, ray_row = _run("ray", folders, backend="ray", workers=args.workers)
        rows = [ray_row]
        same = None
        if local_n:
            local_batch, local_row = _run("in-process", folders[:local_n], backend="local")
            rows.insert(0, local_row)
            same = local_batch.verdicts == ray_batch.verdicts[:local_n]
    headers = ["backend", "workers", "candidates", "wall s", "Ray start s", "wall ms/cand",
               "CPU ms/cand", "accepted", "load avg before", "load avg after"]
    body = [[r["backend"], r["workers"], r["candidates"], r["wall_s"], r["setup_s"],
             r["wall_ms_per_candidate"], r["cpu_ms_per_candidate"], r["accepted"],
             " ".join(map(str, r["load_before"])), " ".join(map(str, r["load_after"]))]
            for r in rows]
    stages = format_stage_table(ray_batch.verdicts)
    md = "\n\n".join([
        f"# craft_validate: {args.count} Tetris variants (seed {args.seed})",
        table(headers, body),
        "Stage table (Ray run):\n\n```\n" + stages + "\n```",
        f"Ray with {args.workers} workers: {ray_row['wall_s']:.0f} s "
        f"({'within' if ray_row['wall_s'] <= TARGET_S else 'OVER'} the {TARGET_S // 60}-min "
        f"target). Identical verdicts in-process and on Ray: {same}. Episodes per candidate: "
        f"{RANDOM_EPISODES} random, {PRIVILEGED_EPISODES} privileged (up to 1000 steps each). "
        "The machine's 2 cores were shared with other work: see the load averages."])
    print(md)
    path = write_result("craft_validate", {
        "count": args.count, "seed": args.seed, "generate_s": round(gen_s, 2), "runs": rows,
        "identical_verdicts": same, "target_s": TARGET_S,
        "stages": stage_counts(ray_batch.verdicts),
        "rejections": sorted({f"{v.stage}/{v.kind}" for v in ray_batch.verdicts
                              if not v.accepted})})
    (RESULTS / "craft_validate.md").write_text(md + "\n")
    print(f"wrote {path} and {RESULTS / 'craft_validate.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
