"""Aggregating evaluations over seeds: mean +- std per regime and mode, gaps, tables, plots."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from trainer.lab.calf.evaluate import evaluate_run, find_runs, gap_stats
from trainer.lab.calf.modes import MODE_LABELS, MODES


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None


def summarise(evals: list[dict[str, Any]], metric: str = "return") -> dict[str, Any]:
    """Group per-run evaluations (``{"config", "modes"}``) by env and regime, seeds paired."""
    groups: dict[tuple[str, str], dict[int, dict]] = defaultdict(dict)
    for ev in evals:
        cfg = ev["config"]
        groups[(cfg["env"], cfg["regime"])][cfg["seed"]] = ev["modes"]
    out: dict[str, Any] = {}
    for (env, reg), by_seed in sorted(groups.items()):
        seeds = sorted(by_seed)
        modes = sorted({m for s in seeds for m in by_seed[s]}, key=MODES.index)
        cell: dict[str, Any] = {"seeds": seeds, "modes": {}}
        for mode in modes:
            vals = [by_seed[s][mode][metric] for s in seeds if mode in by_seed[s]]
            p50 = [by_seed[s][mode]["latency_p50_ms"] for s in seeds if mode in by_seed[s]]
            p95 = [by_seed[s][mode]["latency_p95_ms"] for s in seeds if mode in by_seed[s]]
            entry = {"mean": float(np.mean(vals)), "std": float(np.std(vals)),
                     "per_seed": vals, "latency_p50_ms": _median(p50),
                     "latency_p95_ms": _median(p95),
                     "episodes": [by_seed[s][mode]["episodes"] for s in seeds
                                  if mode in by_seed[s]]}
            if mode != "sim-clean" and "sim-clean" in modes:
                clean = [by_seed[s]["sim-clean"][metric] for s in seeds if mode in by_seed[s]]
                entry |= gap_stats(clean, vals)
            cell["modes"][mode] = entry
        out[f"{env}/{reg}"] = cell
    return out


def markdown_table(summary: dict[str, Any], modes: list[str], scale: float = 1.0,
                   unit: str = "", gap_mode: str | None = None, digits: int = 0) -> str:
    """One row per env/regime, one column per mode: mean +- std (x ``scale``, ``digits``
    decimals)."""
    head = ["regime"] + [MODE_LABELS[m] for m in modes]
    if gap_mode:
        head.append(f"gap {MODE_LABELS[gap_mode]}")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, cell in summary.items():
        row = [key.split("/", 1)[1]]
        for m in modes:
            e = cell["modes"].get(m)
            row.append("-" if e is None else
                       f"{e['mean'] * scale:.{digits}f}{unit} ± {e['std'] * scale:.{digits}f}")
        if gap_mode:
            e = cell["modes"].get(gap_mode, {})
            row.append(f"{100 * e['gap_mean']:.0f}%" if "gap_mean" in e else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def latency_table(summary: dict[str, Any], modes: list[str]) -> str:
    """Median over seeds of end-to-end latency p50 / p95 per mode."""
    head = ["regime"] + [MODE_LABELS[m] for m in modes]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, cell in summary.items():
        row = [key.split("/", 1)[1]]
        for m in modes:
            e = cell["modes"].get(m)
            row.append("-" if e is None or e["latency_p50_ms"] is None else
                       f"{e['latency_p50_ms']:.0f} / {e['latency_p95_ms']:.0f} ms")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot(summary: dict[str, Any], modes: list[str], path: Path, ylabel: str,
         scale: float = 1.0, title: str = "") -> None:
    """Grouped bars (mean +- std over seeds) per regime across modes, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(summary)
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(modes), 3.6))
    width = 0.8 / max(len(keys), 1)
    x = np.arange(len(modes))
    for i, key in enumerate(keys):
        cells = [summary[key]["modes"].get(m) for m in modes]
        means = [c["mean"] * scale if c else np.nan for c in cells]
        stds = [c["std"] * scale if c else 0 for c in cells]
        ax.bar(x + i * width - 0.4 + width / 2, means, width, yerr=stds, capsize=2,
               label=key.split("/", 1)[1])
    ax.set_xticks(x, [MODE_LABELS[m] for m in modes])
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def evaluate_tree(root: Path, modes: tuple[str, ...], episodes: int, rt_episodes: int,
                  rt_max_steps: int | None = None, transport: str = "udp",
                  link: str = "auto", actions: str = "", trust_pickle: bool = False) -> str:
    """Evaluate every run under ``root``; writes ``eval_summary.json``; returns a table."""
    runs = find_runs(root)
    if not runs:
        raise ValueError(f"dir={str(root)!r} holds no trained runs (config.json + model.json)")
    evals = []
    for i, run_dir in enumerate(runs, 1):
        print(f"[{i}/{len(runs)}] evaluating {run_dir}", flush=True)
        evaluate_run(run_dir, modes, episodes, rt_episodes, rt_max_steps, transport, link=link,
                     actions=actions, trust_pickle=trust_pickle)
        evals.append(json.loads((run_dir / "eval.json").read_text()))
    summary = summarise(evals, "return")
    success = summarise(evals, "success")
    (root / "eval_summary.json").write_text(
        json.dumps({"return": summary, "success": success}, indent=2) + "\n")
    ordered = [m for m in MODE_LABELS if m in modes]
    gap = "rt-wifi-degraded" if "rt-wifi-degraded" in modes else None
    return "\n\n".join([
        "Return (mean ± std over seeds):", markdown_table(summary, ordered, gap_mode=gap),
        "Success rate:", markdown_table(success, ordered, 100, "%"),
        "End-to-end latency p50 / p95 (median over seeds):", latency_table(summary, ordered),
    ])
