"""Hard routing vs soft MoE vs soft top-2 over K specialists (thesis Tables 5.8-5.11), on a
MiniGrid pixel task (the 7x7x3 partial symbolic view), plus decisions per second.

Runs: hard (H=10, anti-collapse on), soft MoE, soft top-2 at K=6 and 3 seeds; ablations
H in {5, 20} and anti-collapse off (hard, 3 seeds each). Each run is evaluated over the final
30 episodes, greedy and sampled. Results go to ``bench/results/graph_hard_vs_soft.{json,md,png}``;
finished runs are kept in the JSON and skipped when the script is run again.

    .venv/bin/python bench/graph_hard_vs_soft.py [--steps 30000] [--seeds 0 1 2]
        [--env MiniGrid-Empty-Random-6x6-v0] [--episodes 30]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"
K = 6


def env_factory(env_id: str):
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the environments)
    from minigrid.wrappers import ImgObsWrapper

    return lambda: ImgObsWrapper(gym.make(env_id))


def runs(seeds: list[int]) -> list[tuple[str, dict[str, Any]]]:
    """(name, settings) of every run, main comparison first."""
    out = []
    for seed in seeds:
        out += [(f"hard-H10-s{seed}", {"method": "hard", "H": 10, "ac": True, "seed": seed}),
                (f"soft-s{seed}", {"method": "soft", "top_k": None, "seed": seed}),
                (f"top2-s{seed}", {"method": "soft", "top_k": 2, "seed": seed})]
    for seed in seeds:
        out += [(f"hard-H5-s{seed}", {"method": "hard", "H": 5, "ac": True, "seed": seed}),
                (f"hard-H20-s{seed}", {"method": "hard", "H": 20, "ac": True, "seed": seed}),
                (f"hard-H10-noac-s{seed}", {"method": "hard", "H": 10, "ac": False,
                                            "seed": seed})]
    return out


def train_one(settings: dict[str, Any], env_fn, steps: int, episodes: int) -> dict[str, Any]:
    from trainer.library.routing.hard import HardConfig, HardRouting
    from trainer.library.routing.penalty import UsagePenalty
    from trainer.library.routing.soft import SoftConfig, SoftRouting

    seed = settings["seed"]
    t0 = time.perf_counter()
    if settings["method"] == "hard":
        model: Any = HardRouting(env_fn, HardConfig(
            k=K, horizon=settings["H"], steps=steps, seed=seed,
            anti_collapse=UsagePenalty() if settings["ac"] else None))
    else:
        model = SoftRouting(env_fn, SoftConfig(k=K, top_k=settings["top_k"], steps=steps,
                                               seed=seed))
    model.train()
    train_s = time.perf_counter() - t0
    out: dict[str, Any] = {**settings, "steps": steps, "train_s": train_s,
                           "train_curve": [(h["steps"], h["mean_return"]) for h in model.history]}
    for mode, greedy in (("greedy", True), ("sampled", False)):
        returns, metrics = model.evaluate(episodes, seed=10_000 + 100 * seed, env_fn=env_fn,
                                          greedy=greedy)
        out[mode] = {"mean_return": float(np.mean(returns)), "returns": returns,
                     "success": float(np.mean([r > 0 for r in returns])),
                     "metrics": metrics.as_dict()}
    out["decisions_per_s"] = decisions_per_second(model, env_fn, settings)
    return out


def decisions_per_second(model: Any, env_fn, settings: dict[str, Any], n: int = 3000) -> float:
    """Policy decisions per second on recorded observations (batch of one, one thread)."""
    env = env_fn()
    obs_list, (obs, _) = [], env.reset(seed=0)
    for _ in range(256):
        obs_list.append(obs)
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            obs, _ = env.reset()
    return time_decisions(model, obs_list, settings["method"], n)


def time_decisions(model: Any, obs_list: list[np.ndarray], method: str, n: int = 3000) -> float:
    """Decisions per second of a trained ``model`` (``method`` hard or soft) cycling through
    recorded observations, batch of one, on the calling thread."""
    if method == "hard":
        graph = model.graph()
        graph.reset()
        t0 = time.perf_counter()
        for i in range(n):
            graph.act(obs_list[i % len(obs_list)])
            graph.record(0.0)
    else:
        t0 = time.perf_counter()
        for i in range(n):
            model.net.act_one(model.to_tensor(obs_list[i % len(obs_list)]))
    return n / (time.perf_counter() - t0)


def speed_comparison(env_fn, repeats: int = 5, n: int = 2000) -> dict[str, Any]:
    """Hard vs soft decisions per second at K=6, measured back to back (weights don't matter
    for speed); the best of ``repeats`` alternating rounds for each, to damp CPU contention."""
    from trainer.library.routing.hard import HardConfig, HardRouting
    from trainer.library.routing.soft import SoftConfig, SoftRouting

    models = {"hard": (HardRouting(env_fn, HardConfig(k=K, horizon=10)), {"method": "hard"}),
              "soft": (SoftRouting(env_fn, SoftConfig(k=K)), {"method": "soft"}),
              "top2": (SoftRouting(env_fn, SoftConfig(k=K, top_k=2)), {"method": "soft"})}
    best = {name: 0.0 for name in models}
    for _ in range(repeats):
        for name, (model, settings) in models.items():
            best[name] = max(best[name], decisions_per_second(model, env_fn, settings, n))
    return {"decisions_per_s": best, "hard_over_soft": best["hard"] / best["soft"],
            "hard_over_top2": best["hard"] / best["top2"]}


def summarise(results: dict[str, Any], mode: str) -> dict[str, dict[str, Any]]:
    """Per configuration (run name without the seed): mean/std over seeds of each figure."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for name, r in results.items():
        groups.setdefault(name.rsplit("-s", 1)[0], []).append(r)
    table = {}
    for group, rs in groups.items():
        ev = [r[mode] for r in rs]
        m = [e["metrics"] for e in ev]
        table[group] = {
            "seeds": len(rs),
            "return_mean": float(np.mean([e["mean_return"] for e in ev])),
            "return_std": float(np.std([e["mean_return"] for e in ev])),
            "success": float(np.mean([e["success"] for e in ev])),
            **{key: float(np.mean([x[key] for x in m])) for key in (
                "usage_entropy", "switch_rate", "mean_call_duration", "forced_returns_pct",
                "expert_fp_per_step", "router_fp_per_step")},
            "usage_entropy_std": float(np.std([x["usage_entropy"] for x in m])),
            "decisions_per_s": float(np.mean([r["decisions_per_s"] for r in rs])),
            "train_s": float(np.mean([r["train_s"] for r in rs])),
        }
    return table


LABELS = {"hard-H10": "Hard routing (H=10)", "soft": "Soft MoE", "top2": "Soft top-2",
          "hard-H5": "Hard, H=5", "hard-H20": "Hard, H=20",
          "hard-H10-noac": "Hard, no anti-collapse"}


def markdown(meta: dict[str, Any], tables: dict[str, dict[str, Any]]) -> str:
    lines = [f"Task {meta['env']}, K={K}, {meta['steps']} env steps per run, seeds "
             f"{meta['seeds']}, final {meta['episodes']} episodes per seed; "
             f"{meta['machine']}.", ""]
    for mode, t in tables.items():
        lines += [f"**Evaluation: {mode}**", "",
                  "| configuration | return (mean ± std over seeds) | success | expert FP/step | "
                  "router FP/step | usage entropy | switch rate | mean call duration | "
                  "forced returns | decisions/s |", "|---|---|---|---|---|---|---|---|---|---|"]
        for group, row in t.items():
            lines.append(
                f"| {LABELS.get(group, group)} | {row['return_mean']:.3f} ± {row['return_std']:.3f}"
                f" | {100 * row['success']:.0f}% | {row['expert_fp_per_step']:.2f} | "
                f"{row['router_fp_per_step']:.3f} | {row['usage_entropy']:.2f} ± "
                f"{row['usage_entropy_std']:.2f} | {row['switch_rate']:.3f} | "
                f"{row['mean_call_duration']:.1f} | {row['forced_returns_pct']:.1f}% | "
                f"{row['decisions_per_s']:.0f} |")
        lines.append("")
    speed = meta.get("speed")
    if speed:
        d = speed["decisions_per_s"]
        lines.append(f"Wall-clock decisions per second at K={K} (batch of one, one thread, best of "
                     f"alternating rounds): hard {d['hard']:.0f}, soft top-2 {d['top2']:.0f}, "
                     f"soft MoE {d['soft']:.0f}; hard/soft = {speed['hard_over_soft']:.1f}x, "
                     f"hard/top-2 = {speed['hard_over_top2']:.1f}x.")
    return "\n".join(lines) + "\n"


def plot(tables: dict[str, dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = tables["sampled"]
    groups = list(t)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    names = [LABELS.get(g, g) for g in groups]
    axes[0].bar(names, [t[g]["return_mean"] for g in groups],
                yerr=[t[g]["return_std"] for g in groups], color="C0")
    axes[0].set_title("return (sampled eval, mean ± std over seeds)")
    axes[1].bar(names, [t[g]["expert_fp_per_step"] + t[g]["router_fp_per_step"] for g in groups],
                color="C1")
    axes[1].set_title("forward passes per step (expert + router)")
    axes[2].bar(names, [t[g]["usage_entropy"] for g in groups], color="C2")
    axes[2].axhline(np.log(K), color="k", linestyle=":", linewidth=0.8)
    axes[2].set_title("usage entropy (nats; dotted: log K)")
    for ax in axes:
        ax.tick_params(axis="x", rotation=60, labelsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--env", default="MiniGrid-Empty-Random-6x6-v0")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--only", nargs="*", help="run only these run names")
    args = p.parse_args()
    torch.set_num_threads(1)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "graph_hard_vs_soft.json"
    doc = json.loads(path.read_text()) if path.exists() else {}
    meta = {"env": args.env, "steps": args.steps, "seeds": args.seeds, "episodes": args.episodes,
            "machine": f"{platform.processor() or platform.machine()}, torch "
                       f"{torch.__version__}, 1 thread"}
    if doc.get("meta", {}).get("steps") != args.steps or doc.get("meta", {}).get("env") != args.env:
        doc = {}
    doc["meta"] = meta
    results = doc.setdefault("runs", {})
    env_fn = env_factory(args.env)
    for name, settings in runs(args.seeds):
        if name in results or (args.only and name not in args.only):
            continue
        r = train_one(settings, env_fn, args.steps, args.episodes)
        results[name] = r
        print(f"{name}: train {r['train_s']:.0f}s greedy {r['greedy']['mean_return']:.3f} "
              f"sampled {r['sampled']['mean_return']:.3f} "
              f"H(usage) {r['sampled']['metrics']['usage_entropy']:.2f} "
              f"dec/s {r['decisions_per_s']:.0f}", flush=True)
        path.write_text(json.dumps(doc, indent=1))
    meta["speed"] = speed_comparison(env_fn)
    tables = {mode: summarise(results, mode) for mode in ("greedy", "sampled")}
    doc["tables"] = tables
    path.write_text(json.dumps(doc, indent=1))
    (RESULTS / "graph_hard_vs_soft.md").write_text(markdown(meta, tables))
    plot(tables, RESULTS / "graph_hard_vs_soft.png")
    print(markdown(meta, tables))


if __name__ == "__main__":
    main()
