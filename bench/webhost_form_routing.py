"""Hard routing vs soft MoE over typing, clicking and scrolling units on a multi-step MiniWoB++
form (login-user) in BrowserEnv: Xvfb + Chromium, pixels in, HID reports out (thesis 5.7.8,
BrowserEnv transfer evaluation).

The form environment is :class:`trainer.hosts.webhost.form.FormEnv` (wait, 4x10 grid of clicks,
type the instruction's first or second quoted value, scroll down/up). K = 3 units (expert0 =
typing, expert1 = clicking, expert2 = scrolling, each restricted to its kind of action and
wait) under a router: hard routing (one unit per call, committed for H steps) with the thesis's
anti-collapse penalty and without it, or a soft mixture of all three every step. All start
from the same warm start: the router and units imitate ``--demos`` episodes of the DOM teacher
played through HID (:mod:`trainer.lab.web_students.form_units`), then PPO runs ``--steps``
environment steps per seed.
Evaluation: ``--episodes`` greedy episodes on seeds 10000.. (the same for every run), the
warm start alone and the teacher included. The hard graph's evaluation episodes of the first
seed are written as a call trace (JSON lines) and drawn as a timeline.

Results: ``bench/results/webhost_form_routing.{json,md,png}``, the trace
``webhost_form_routing_trace.jsonl`` and ``webhost_form_routing_timeline.png``. Finished
runs are kept in the JSON and skipped when the script is run again with the same settings.

    .venv/bin/python -m bench.webhost_form_routing [--steps 1536] [--seeds 0 1 2]
        [--horizon 2] [--demos 40] [--episodes 30]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.common import RESULTS, machine
from bench.graph_hard_vs_soft import summarise, time_decisions
from trainer.hosts.webhost.form import UNITS, FormEnv, FormTeacher, play_form_episode

K = len(UNITS)
EVAL_SEED = 10_000
N_STEPS = 512
STEM = "webhost_form_routing"


def runs(seeds: list[int], horizon: int) -> list[tuple[str, dict[str, Any]]]:
    """(name, settings) of every run: the warm start alone (once each), then per seed hard
    routing with the anti-collapse penalty (the thesis's), without it, and soft MoE."""
    hard = {"method": "hard", "H": horizon}
    out = [(f"warm-hard-H{horizon}-s{seeds[0]}", {**hard, "ac": True, "seed": seeds[0],
                                                   "train": False}),
           (f"warm-soft-s{seeds[0]}", {"method": "soft", "seed": seeds[0], "train": False})]
    for seed in seeds:
        out += [(f"hard-H{horizon}-s{seed}", {**hard, "ac": True, "seed": seed, "train": True}),
                (f"hard-H{horizon}-noac-s{seed}", {**hard, "ac": False, "seed": seed,
                                                   "train": True}),
                (f"soft-s{seed}", {"method": "soft", "seed": seed, "train": True})]
    return out


def collect(env: FormEnv, episodes: int, first_seed: int, gamma: float = 0.99
            ) -> tuple[list[np.ndarray], list[int], list[float], list[float]]:
    """Teacher episodes on seeds first_seed..: observations, actions, discounted returns to
    go, episode returns."""
    teacher = FormTeacher(env)
    obs, actions, to_go, returns = [], [], [], []
    for i in range(episodes):
        ret, pairs, _ = play_form_episode(env, teacher, seed=first_seed + i)
        obs += [o for o, _ in pairs]
        actions += [a for _, a in pairs]
        to_go += [ret * gamma ** (len(pairs) - 1 - t) for t in range(len(pairs))]
        returns.append(ret)
    return obs, actions, to_go, returns


def warm_start(env: FormEnv, obs: list[np.ndarray], actions: list[int], to_go: list[float],
               updates: int) -> tuple[dict[str, Any], dict[str, float], float]:
    """The imitation warm start (policies on the teacher's actions, value heads on its
    return to go): state dicts of router and units, accuracies, seconds."""
    from trainer.lab.web_students.form_units import form_nets, imitate

    torch.manual_seed(0)
    router, units = form_nets(env)(K, int(env.action_space.n))
    t0 = time.perf_counter()
    accuracy = imitate(router, units, env, obs, actions, updates=updates, values=to_go, seed=0)
    state = {"router": router.state_dict(), "units": [u.state_dict() for u in units]}
    return state, accuracy, time.perf_counter() - t0


def build(settings: dict[str, Any], env_fn: Callable[[], FormEnv], steps: int,
          warm: dict[str, Any], lr: float) -> Any:
    """A hard or soft model over the form's units, loaded with the warm start."""
    from trainer.lab.web_students.form_units import form_nets, pixel_tensor
    from trainer.library.routing.hard import HardConfig, HardRouting
    from trainer.library.routing.penalty import UsagePenalty
    from trainer.library.routing.ppo import PPOConfig
    from trainer.library.routing.soft import SoftConfig, SoftRouting

    probe = env_fn()
    make_nets = form_nets(probe)
    probe.close()
    ppo = PPOConfig(lr=lr)
    if settings["method"] == "hard":
        cfg = HardConfig(k=K, horizon=settings["H"], steps=steps, n_steps=N_STEPS,
                         seed=settings["seed"], ppo=ppo,
                         anti_collapse=UsagePenalty() if settings["ac"] else None)
        model: Any = HardRouting(env_fn, cfg, to_tensor=pixel_tensor, make_nets=make_nets)
        router, units = model.router_net, model.expert_nets
    else:
        model = SoftRouting(env_fn, SoftConfig(k=K, steps=steps, n_steps=N_STEPS,
                                               seed=settings["seed"], ppo=ppo),
                            to_tensor=pixel_tensor, make_nets=make_nets)
        router, units = model.net.router, list(model.net.experts)
    router.load_state_dict(warm["router"])
    for unit, state in zip(units, warm["units"], strict=True):
        unit.load_state_dict(state)
    return model


def evaluate(model: Any, settings: dict[str, Any], env_fn: Callable[[], FormEnv],
             episodes: int, trace_path: Path | None = None) -> dict[str, Any]:
    """Greedy episodes on the shared evaluation seeds: returns, success, routing metrics."""
    from trainer.library.graph.call_trace import TraceWriter

    env = env_fn()
    try:
        if settings["method"] == "hard":
            with TraceWriter(trace_path) as trace:
                returns, metrics = model.evaluate(episodes, seed=EVAL_SEED, env_fn=lambda: env,
                                                  trace=trace, greedy=True)
        else:
            returns, metrics = model.evaluate(episodes, seed=EVAL_SEED, env_fn=lambda: env,
                                              greedy=True)
    finally:
        env.close()
    return {"mean_return": float(np.mean(returns)), "returns": returns,
            "success": float(np.mean([r > 0 for r in returns])), "metrics": metrics.as_dict()}


def one_run(settings: dict[str, Any], env_fn: Callable[[], FormEnv], steps: int,
            warm: dict[str, Any], lr: float, episodes: int, obs: list[np.ndarray],
            trace: Path | None) -> dict[str, Any]:
    """Train (unless a warm-start row) and evaluate one configuration and seed."""
    train_steps = steps if settings["train"] else 0
    model = build(settings, env_fn, train_steps, warm, lr)
    t0 = time.perf_counter()
    if settings["train"]:
        model.train()
    else:
        model.env.close()
    train_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    result = evaluate(model, settings, env_fn, episodes, trace)
    eval_s = time.perf_counter() - t1
    steps_done = model.history[-1]["steps"] if model.history else 0
    return {**settings, "steps": train_steps, "train_s": train_s, "eval_s": eval_s,
            "train_steps_per_s": steps_done / train_s if steps_done else None,
            "train_curve": [(h["steps"], h["mean_return"]) for h in model.history],
            "greedy": result,
            "decisions_per_s": max(time_decisions(model, obs, settings["method"], 300)
                                   for _ in range(3))}


def table(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """:func:`bench.graph_hard_vs_soft.summarise` plus success spread and per-unit usage."""
    out = summarise(results, "greedy")
    for group, row in out.items():
        rs = [r for n, r in results.items() if n.rsplit("-s", 1)[0] == group]
        row["success_std"] = float(np.std([r["greedy"]["success"] for r in rs]))
        row["usage"] = np.mean([r["greedy"]["metrics"]["usage"] for r in rs], axis=0).tolist()
        speeds = [r["train_steps_per_s"] for r in rs if r.get("train_steps_per_s")]
        row["train_steps_per_s"] = float(np.mean(speeds)) if speeds else None
    return out


def label(group: str) -> str:
    """A table row's name."""
    warm = group.startswith("warm-")
    base = group.removeprefix("warm-")
    if base.startswith("hard"):
        h = base.split("-H")[1]
        name = (f"Hard routing (H={h.split('-')[0]}), no anti-collapse" if h.endswith("-noac")
                else f"Hard routing (H={h}), anti-collapse")
    else:
        name = "Soft MoE"
    return f"{name}, warm start only" if warm else f"{name}, warm start + PPO"


def markdown(meta: dict[str, Any], rows: dict[str, dict[str, Any]]) -> str:
    m = meta["machine"]
    lines = [f"MiniWoB++ {meta['task']} in BrowserEnv (Xvfb + Chromium, 105x80 task-area "
             f"pixels, HID actions: wait, {meta['grid'][0]}x{meta['grid'][1]} click grid, type "
             f"value 1/2, scroll down/up; raw reward, max {meta['max_steps']} steps). K={K} "
             f"units (typing, clicking, scrolling); warm start: imitation of {meta['demos']} "
             f"DOM-teacher episodes ({meta['demo_steps']} steps; router / unit training "
             f"accuracy {meta['imitation_accuracy']}); PPO (lr {meta['lr']:g}, {N_STEPS}-step "
             f"rollouts) {meta['steps']} env steps per seed, "
             f"seeds {meta['seeds']}; {meta['episodes']} greedy evaluation episodes per run "
             f"(seeds {EVAL_SEED}..). {m['cpu']}, {m['cores']} cores, no GPU, torch 1 thread; "
             f"bench wall clock {meta.get('wall_s', 0):.0f} s.", "",
             "| configuration | seeds | success (mean ± std over seeds) | return | usage "
             "typing / clicking / scrolling | usage entropy | switch rate | mean call duration "
             "| forced returns | expert FP/step | router FP/step | decisions/s | train env "
             "steps/s |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    t = meta["teacher"]
    lines.append(f"| DOM teacher (privileged) | - | {100 * t['success']:.0f}% | "
                 f"{t['mean_return']:.2f} | - | - | - | - | - | - | - | - | - |")
    for group, row in rows.items():
        usage = " / ".join(f"{100 * u:.0f}%" for u in row["usage"])
        speed = row["train_steps_per_s"]
        hard = group.removeprefix("warm-").startswith("hard")
        call = f"{row['mean_call_duration']:.2f}" if hard else "-"
        forced = f"{row['forced_returns_pct']:.1f}%" if hard else "-"
        lines.append(
            f"| {label(group)} | {row['seeds']} | {100 * row['success']:.1f}% ± "
            f"{100 * row['success_std']:.1f} | {row['return_mean']:.2f} ± "
            f"{row['return_std']:.2f} | {usage} | {row['usage_entropy']:.2f} | "
            f"{row['switch_rate']:.3f} | {call} | {forced} | "
            f"{row['expert_fp_per_step']:.2f} | {row['router_fp_per_step']:.2f} | "
            f"{row['decisions_per_s']:.0f} | {f'{speed:.1f}' if speed else '-'} |")
    return "\n".join(lines) + "\n"


def plot(rows: dict[str, dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(rows)
    names = [label(g).replace(", ", "\n") for g in groups]
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    axes[0].bar(names, [100 * rows[g]["success"] for g in groups],
                yerr=[100 * rows[g]["success_std"] for g in groups], color="C0")
    axes[0].set_title("success, greedy evaluation (mean ± std over seeds)")
    axes[0].set_ylim(0, 105)
    bottom = np.zeros(len(groups))
    for i, unit in enumerate(UNITS):
        share = np.array([100 * rows[g]["usage"][i] for g in groups])
        axes[1].bar(names, share, bottom=bottom, color=f"C{i + 1}", label=unit)
        bottom += share
    axes[1].set_title("unit usage (% of steps; soft: mean mixture weight)")
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1536, help="PPO env steps per run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--horizon", type=int, default=2, help="hard routing's commitment H")
    p.add_argument("--demos", type=int, default=40, help="teacher episodes for the warm start")
    p.add_argument("--lr", type=float, default=1e-4, help="PPO learning rate (fine-tuning)")
    p.add_argument("--imitation-updates", type=int, default=400,
                   help="minibatch updates per network in the warm start")
    p.add_argument("--episodes", type=int, default=30, help="evaluation episodes per run")
    p.add_argument("--max-steps", type=int, default=20)
    p.add_argument("--task", default="login-user")
    args = p.parse_args()
    for field, value, lo, hi in (("steps", args.steps, N_STEPS, 1_000_000),
                                 ("horizon", args.horizon, 1, 20), ("demos", args.demos, 1, 2000),
                                 ("episodes", args.episodes, 1, 1000)):
        if not lo <= value <= hi:
            p.error(f"--{field} = {value}: out of range {lo}..{hi}")
    torch.set_num_threads(1)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{STEM}.json"
    key = {"task": args.task, "steps": args.steps, "horizon": args.horizon, "demos": args.demos,
           "imitation_updates": args.imitation_updates,
           "lr": args.lr, "max_steps": args.max_steps,
           "episodes": args.episodes}
    doc = json.loads(path.read_text()) if path.exists() else {}
    if {k: doc.get("meta", {}).get(k) for k in key} != key:
        doc = {}
    meta = doc.setdefault("meta", {})
    meta.update(key, seeds=args.seeds, machine=machine(), grid=[4, 10])
    results = doc.setdefault("runs", {})
    todo = [(n, s) for n, s in runs(args.seeds, args.horizon) if n not in results]
    t_start = time.perf_counter()
    from trainer.hosts.webhost.web_host import WebHost

    with WebHost(args.task) as host:
        def env_fn() -> FormEnv:
            return FormEnv(None, host=host, max_steps=args.max_steps)

        env = env_fn()
        try:
            t0 = time.perf_counter()
            obs, actions, to_go, demo_returns = collect(env, args.demos, 0)
            collect_s = time.perf_counter() - t0
            *_, teacher_returns = collect(env, args.episodes, EVAL_SEED)
            warm, accuracy, fit_s = warm_start(env, obs, actions, to_go, args.imitation_updates)
        finally:
            env.close()
        meta.update(demo_steps=len(actions), demo_success=float(np.mean(np.array(demo_returns)
                                                                        > 0)),
                    collect_s=collect_s, imitation_s=fit_s,
                    imitation_accuracy={k: round(v, 3) for k, v in accuracy.items()},
                    teacher={"success": float(np.mean(np.array(teacher_returns) > 0)),
                             "mean_return": float(np.mean(teacher_returns))})
        print(f"warm start: {args.demos} demos ({len(actions)} steps) in {collect_s:.0f}s, "
              f"imitation {fit_s:.0f}s, accuracy {meta['imitation_accuracy']}; teacher success "
              f"{100 * meta['teacher']['success']:.0f}%", flush=True)
        first_hard = f"hard-H{args.horizon}-s{args.seeds[0]}"
        for name, settings in todo:
            trace = RESULTS / f"{STEM}_trace.jsonl" if name == first_hard else None
            r = one_run(settings, env_fn, args.steps, warm, args.lr, args.episodes, obs, trace)
            results[name] = r
            m = r["greedy"]["metrics"]
            print(f"{name}: train {r['train_s']:.0f}s eval {r['eval_s']:.0f}s success "
                  f"{100 * r['greedy']['success']:.0f}% return {r['greedy']['mean_return']:.2f} "
                  f"usage {[round(u, 2) for u in m['usage']]} switch {m['switch_rate']:.3f} "
                  f"dec/s {r['decisions_per_s']:.0f}", flush=True)
            path.write_text(json.dumps(doc, indent=1))
    meta["wall_s"] = meta.get("wall_s", 0.0) + time.perf_counter() - t_start
    rows = table(results)
    doc["table"] = rows
    path.write_text(json.dumps(doc, indent=1))
    (RESULTS / f"{STEM}.md").write_text(markdown(meta, rows))
    plot(rows, RESULTS / f"{STEM}.png")
    trace_path = RESULTS / f"{STEM}_trace.jsonl"
    if trace_path.exists():
        from trainer.library.graph.call_trace import plot_timeline, read_trace

        plot_timeline(read_trace(trace_path), RESULTS / f"{STEM}_timeline.png",
                      title=f"hard routing (H={args.horizon}) on {args.task}, evaluation "
                            "episodes: expert0 typing, expert1 clicking, expert2 scrolling")
    print(markdown(meta, rows))
    print(f"wrote {path}, {STEM}.md, {STEM}.png, {STEM}_timeline.png")


if __name__ == "__main__":
    main()
