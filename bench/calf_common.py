"""Shared steps of the CALF table benchmarks: train missing runs, evaluate, write results."""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def parser(doc: str, steps: int, rt_episodes: int,
           seeds: tuple[int, ...] = (0, 1, 2)) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc)
    p.add_argument("--runs", default="/tmp/calf_runs", help="where trained policies live")
    p.add_argument("--seeds", type=int, nargs="+", default=list(seeds))
    p.add_argument("--steps", type=int, default=steps, help="training steps per seed")
    p.add_argument("--episodes", type=int, default=50, help="virtual-clock episodes per mode")
    p.add_argument("--rt-episodes", type=int, default=rt_episodes,
                   help="real-time episodes per link and seed")
    p.add_argument("--reeval", action="store_true", help="evaluate again even if done")
    p.add_argument("--extra-full-steps", type=int, nargs="+", default=[],
                   help="also train and evaluate the full regime at these budgets, an extra "
                        "row 'full-<N>k' each (runs under RUNS/steps<N>)")
    p.add_argument("--scheduled-steps", type=int, default=0,
                   help="also train and evaluate the full regime with an action schedule and "
                        "plans (see --schedule-ms, --plan-length), crediting the entries that "
                        "acted, at this budget, as an extra row 'full-sched' (runs under "
                        "RUNS/acted<MS>x<H>-steps<N>)")
    p.add_argument("--whole-plan-steps", type=int, default=0,
                   help="the same, crediting whole plans (plain PPO), as an extra row "
                        "'full-sched-whole' (runs under RUNS/sched<MS>x<H>-steps<N>)")
    p.add_argument("--schedule-ms", type=float, default=160.0,
                   help="action schedule of the full-sched row")
    p.add_argument("--plan-length", type=int, default=10,
                   help="plan length of the full-sched row")
    p.add_argument("--wait", action="store_true",
                   help="wait for runs trained elsewhere (e.g. by `calf train`) instead of "
                        "training them here")
    return p


WAIT = {"enabled": False}


def ensure_trained(runs: Path, env: str, regime: str, seeds: list[int], steps: int,
                   **config: Any) -> list[Path]:
    """Train each seed not yet trained at this budget (and ``config``, more ``CalfTrainConfig``
    fields); returns the run directories."""
    from trainer.lab.calf.calf_training import CalfTrainConfig, train_calf

    dirs = []
    for seed in seeds:
        d = runs / env / regime / f"seed{seed}"
        cfg_path = d / "config.json"
        while WAIT["enabled"] and not (d / "model.zip").exists():
            time.sleep(10)
        wanted = CalfTrainConfig(env=env, regime=regime, seed=seed, steps=steps, **config)
        have = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
        fields = wanted.delivery() | ({"plan_credit": wanted.plan_credit}
                                      if wanted.plan_length > 1 else {})
        if have.get("steps") != steps or any(have.get(k, v) != v for k, v in fields.items()):
            if WAIT["enabled"]:
                raise SystemExit(f"{d} was trained for steps={have.get('steps')} "
                                 f"{ {k: have.get(k) for k in fields} }, not the steps={steps} "
                                 f"{fields} asked for; --wait only evaluates runs as asked")
            print(f"training {env}/{regime}/seed{seed} for {steps} steps {config}", flush=True)
            train_calf(wanted, d)
        dirs.append(d)
    return dirs


def ensure_evaluated(dirs: list[Path], modes: tuple[str, ...], episodes: int, rt_episodes: int,
                     reeval: bool) -> list[dict[str, Any]]:
    """Evaluate each run in the modes it lacks; returns the runs' eval records."""
    from trainer.lab.calf.calf_envs import env_spec
    from trainer.lab.calf.evaluate import evaluate_run, recorded_actions

    out = []
    for d in dirs:
        path = d / "eval.json"
        record = json.loads(path.read_text()) if path.exists() and not reeval else {}
        # an evaluation with other actions than the environment's is redone
        actions = env_spec(record["config"]["env"]).eval_actions if record else ""
        have = record["modes"] if record and recorded_actions(record) == actions else {}
        missing = tuple(m for m in modes if m not in have)
        if missing:
            print(f"evaluating {d} in {', '.join(missing)}", flush=True)
            evaluate_run(d, missing, episodes, rt_episodes)  # adds them to eval.json
        record = json.loads(path.read_text())
        record["modes"] = {m: record["modes"][m] for m in modes}
        out.append(record)
    return out


def extra_full_label(steps: int) -> str:
    return f"full-{steps // 1000}k"


def extra_full(runs: Path, args: argparse.Namespace, modes: tuple[str, ...],
               env: str = "cartpole") -> list[dict[str, Any]]:
    """The full regime at each ``--extra-full-steps`` budget, relabelled ``full-<N>k``."""
    out = []
    for steps in args.extra_full_steps:
        dirs = ensure_trained(runs / f"steps{steps}", env, "full", args.seeds, steps)
        evals = ensure_evaluated(dirs, modes, args.episodes, args.rt_episodes, args.reeval)
        for ev in evals:
            ev["config"]["regime"] = extra_full_label(steps)
        out += evals
    return out


SCHEDULED_ROWS = {  # plan credit: (row label, run folder prefix, budget argument)
    "acted": ("full-sched", "acted", "scheduled_steps"),
    "whole": ("full-sched-whole", "sched", "whole_plan_steps"),
}


def _scheduled_rows(args: argparse.Namespace) -> list[tuple[str, str, str, int]]:
    """(plan credit, label, folder prefix, steps) of each scheduled row asked for."""
    return [(credit, label, prefix, getattr(args, budget))
            for credit, (label, prefix, budget) in SCHEDULED_ROWS.items() if getattr(args, budget)]


def scheduled_full(runs: Path, args: argparse.Namespace, modes: tuple[str, ...],
                   env: str = "cartpole") -> list[dict[str, Any]]:
    """The full regime with an action schedule and plans, one relabelled row per credit."""
    evals = []
    for credit, label, prefix, steps in _scheduled_rows(args):
        root = runs / f"{prefix}{args.schedule_ms:g}x{args.plan_length}-steps{steps}"
        dirs = ensure_trained(root, env, "full", args.seeds, steps,
                              action_schedule_ms=args.schedule_ms, plan_length=args.plan_length,
                              plan_credit=credit)
        row = ensure_evaluated(dirs, modes, args.episodes, args.rt_episodes, args.reeval)
        for ev in row:
            ev["config"]["regime"] = label
        evals += row
    return evals


def extra_rows(runs: Path, args: argparse.Namespace, modes: tuple[str, ...],
               env: str = "cartpole") -> tuple[list[dict[str, Any]], list[str]]:
    """The optional extra rows (``full-<N>k``, ``full-sched``, ``full-sched-whole``) of
    ``env``: their evaluations and labels."""
    evals = extra_full(runs, args, modes, env) + scheduled_full(runs, args, modes, env)
    labels = [extra_full_label(steps) for steps in args.extra_full_steps]
    return evals, labels + [label for _, label, _, _ in _scheduled_rows(args)]


def extra_rows_note(args: argparse.Namespace) -> str:
    """What the extra rows are, for a table's caption ("" without any)."""
    note = "".join(f" ({extra_full_label(steps)}: full at {steps} steps)"
                   for steps in args.extra_full_steps)
    credit_words = {"acted": "crediting the entries that acted",
                    "whole": "crediting whole plans"}
    for credit, label, _, steps in _scheduled_rows(args):
        note += (f" ({label}: full with a {args.schedule_ms:g} ms action schedule and plans of "
                 f"{args.plan_length}, {credit_words[credit]}, {steps} steps)")
    return note


def extra_rows_record(args: argparse.Namespace) -> dict[str, Any]:
    """The extra rows' budgets, for a table's JSON."""
    return {"extra_full_steps": args.extra_full_steps,
            "scheduled": {"steps": args.scheduled_steps, "whole_plan_steps":
                          args.whole_plan_steps, "schedule_ms": args.schedule_ms,
                          "plan_length": args.plan_length}}


def gap_findings(summary: dict[str, Any], env: str, rows: list[str], metric: str = "return",
                 scale: float = 1.0, unit: str = "") -> list[str]:
    """One line per Wi-Fi-degraded mode and row: its gap against the baseline's, how many times
    smaller, and a paired t-test across seeds of ``metric`` (shown x ``scale``)."""
    from trainer.lab.calf.evaluate import compare_regimes

    lines: list[str] = []
    if f"{env}/baseline" not in summary:
        return lines
    for mode in ("sim-degraded", "rt-wifi-degraded"):
        base = summary[f"{env}/baseline"]["modes"][mode]
        for name in rows:
            row = summary[f"{env}/{name}"]["modes"][mode]
            t = compare_regimes(row["per_seed"], base["per_seed"])
            reduction = (f"reduction {base['gap_mean'] / row['gap_mean']:.2f}x"
                         if row["gap_mean"] > 0 else "gap closed")
            test = f"paired t={t['t']:.2f}, p={t['p']:.3g}" if t else "no paired test"
            lines.append(f"- {mode}: gap baseline {100 * base['gap_mean']:.0f}% vs {name} "
                         f"{100 * row['gap_mean']:.0f}% ({reduction}); {name} vs baseline {metric} "
                         f"{row['mean'] * scale:.0f}{unit} vs {base['mean'] * scale:.0f}{unit}, "
                         f"{test}")
    return lines


def episodes_note(summary: dict[str, Any]) -> str:
    """Episodes per seed in each mode, as evaluated (e.g. real-time modes extended later)."""
    from trainer.lab.calf.report import MODE_LABELS

    counts: dict[str, set[int]] = {}
    for cell in summary.values():
        for mode, entry in cell["modes"].items():
            counts.setdefault(mode, set()).update(entry["episodes"])
    parts = [f"{MODE_LABELS[m]} {'/'.join(map(str, sorted(c)))}" for m, c in counts.items()]
    return "Episodes per seed: " + ", ".join(parts) + "."


def machine() -> str:
    import os

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared), " \
           f"Python {platform.python_version()}"


def write(name: str, markdown: str, data: dict[str, Any]) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    data = data | {"machine": machine(), "written": time.strftime("%Y-%m-%d %H:%M:%S")}
    (RESULTS / f"{name}.md").write_text(markdown + "\n")
    (RESULTS / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
    print(markdown)
