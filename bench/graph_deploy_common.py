"""Shared parts of the distributed policy-graph benchmarks (thesis Tables 8.6 and 8.7).

Trains units with SB3 PPO, writes one graph config per deployment, runs each config in split
mode (desktop units in a separate server process, reached over loopback TCP through a CALF
WallClockShim with the Wi-Fi-normal preset) and summarises return/success and end-to-end
decision latency (observation emitted to action in hand, p50/p95).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
REMOTE = {"placement": "desktop"}  # a unit served by the desktop process


def train_ppo(env_fn: Callable[[], Any], steps: int, path: Path, seed: int,
              **kwargs: Any) -> float:
    """Train SB3 PPO (MlpPolicy) on ``env_fn`` and save it; returns seconds taken."""
    from trainer.library.run_files import has_policy, save_policy

    if has_policy(path):
        return 0.0
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    t0 = time.perf_counter()
    vec = make_vec_env(env_fn, n_envs=kwargs.pop("n_envs", 4), seed=seed)
    model = PPO("MlpPolicy", vec, seed=seed, device="cpu", verbose=0, **kwargs)
    model.learn(steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    save_policy(model, path)  # what the graph's sb3 units read (the .zip is a pickle)
    return time.perf_counter() - t0


def toml_config(units: dict[str, dict[str, Any]], root: str, *, max_depth: int = 1,
                network: str = "wifi-normal", seed: int = 0,
                env: dict[str, Any] | None = None) -> str:
    """A graph config as TOML text (values: str, int, float, bool, list of str, flat dict)."""
    def value(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(json.dumps(x) for x in v) + "]"
        return repr(v)

    lines = ["[graph]", f'root = "{root}"', f"max_depth = {max_depth}", ""]
    for name, body in units.items():
        lines.append(f"[units.{name}]")
        lines += [f"{k} = {value(v)}" for k, v in body.items()]
        lines.append("")
    if env:
        lines += ["[env]", *(f"{k} = {value(v)}" for k, v in env.items()), ""]
    lines += ["[network]", f'preset = "{network}"', f"seed = {seed}", ""]
    return "\n".join(lines)


def deployment_configs(work: Path, unit: dict[str, Any], hierarchy: dict[str, dict[str, Any]],
                       seed: int, env: dict[str, Any]) -> dict[str, Path]:
    """The three deployments compared (flat on the desktop, flat on the device, the
    ``hierarchy`` rooted at its ``manager``), written as TOML configs into ``work``.

    ``unit`` holds the flat policy's settings (it is loaded from ``flat.zip``).
    """
    flat = {"path": "flat.zip", **unit}
    graphs = {
        "Flat (desktop)": toml_config({"flat": {**flat, **REMOTE}}, "flat", seed=seed, env=env),
        "Flat (device)": toml_config({"flat": flat}, "flat", seed=seed, env=env),
        "Hierarchical (distributed)": toml_config(hierarchy, "manager", seed=seed, env=env),
    }
    paths = {}
    for i, (name, text) in enumerate(graphs.items()):
        paths[name] = work / f"config_{i}.toml"
        paths[name].write_text(text)
    return paths


def evaluate(config: Path, env_fn: Callable[[], Any], episodes: int, seed: int,
             control_period_ms: float | None, trace_path: Path | None = None,
             success: Callable[[float, dict], bool] | None = None) -> dict[str, Any]:
    """Run ``episodes`` in split mode; returns returns, success, latency percentiles."""
    from trainer.library.graph.call_trace import TraceWriter
    from trainer.library.graph.deploy import deploy
    from trainer.library.graph.graph_config import load_config

    cfg = load_config(config)
    cfg.env["control_period_ms"] = control_period_ms  # None: the environment waits
    env = env_fn()
    returns, wins, lat, fallbacks, held, decisions = [], [], [], 0, 0, 0
    with TraceWriter(trace_path) as trace, \
            deploy(cfg, str(config), mode="split", trace=trace, seed=seed) as dep:
        for ep in range(episodes):
            res = dep.graph.run_episode(env, seed=seed + ep)
            returns.append(res.ret)
            wins.append(bool(success(res.ret, res.info)) if success else False)
            lat += res.latencies_s
            fallbacks += res.fallbacks
            held += res.held_steps
            decisions += res.decisions
        shim = dep.shim.stats() if dep.shim is not None else None
        events = trace.events
    env.close()
    ms = 1e3 * np.asarray(lat)
    remote_steps = sum(1 for e in events if e["event"] == "act" and
                       cfg.spec.units[e["by"]].placement == "desktop")
    acts = sum(1 for e in events if e["event"] == "act")
    return {
        "returns": returns, "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)), "success_rate": float(np.mean(wins)),
        "latency_p50_ms": float(np.percentile(ms, 50)),
        "latency_p95_ms": float(np.percentile(ms, 95)),
        "decisions": decisions, "held_steps": held, "fallbacks": fallbacks,
        "desktop_decisions_pct": 100.0 * remote_steps / max(1, acts), "shim": shim,
        "latencies_ms": ms.round(3).tolist(),
    }


def write_outputs(name: str, doc: dict[str, Any], md: str, rows: dict[str, dict[str, Any]],
                  metric: str, metric_label: str) -> None:
    """JSON, markdown and a PNG (metric bars and latency CDFs) under bench/results/."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(doc, indent=1))
    (RESULTS / f"{name}.md").write_text(md)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    labels = list(rows)
    axes[0].bar(labels, [rows[k][metric] for k in labels],
                yerr=[rows[k].get("return_std", 0) if metric == "return_mean" else 0
                      for k in labels], color=["C0", "C1", "C2"][: len(labels)])
    axes[0].set_title(metric_label)
    axes[0].tick_params(axis="x", rotation=30, labelsize=6)
    for i, k in enumerate(labels):
        ms = np.sort(rows[k]["latencies_ms"])
        axes[1].plot(ms, np.linspace(0, 1, ms.size), label=k, color=f"C{i}")
    axes[1].set_xscale("symlog", linthresh=1.0)
    axes[1].set_xlabel("end-to-end decision latency (ms)")
    axes[1].set_title("latency CDF (Wi-Fi-normal emulated)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{name}.png", dpi=100)
    plt.close(fig)
