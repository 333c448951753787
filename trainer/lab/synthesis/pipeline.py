"""The synthesis pipeline: stages, their artefacts, and a resumable run directory.

Each stage writes its artefacts into the run directory and records itself (seconds, artefacts,
a summary) in ``manifest.json``; a stage whose artefacts all exist is skipped, so an
interrupted run resumes where it stopped and a finished one is only re-read. Delete an
artefact to redo its stage (later stages read their inputs from the files, so delete theirs
too when an earlier result should propagate).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainer.lab.synthesis import export, regimes, rollouts
from trainer.lab.synthesis.baselines import SPECIALIST_DATA, Condition, condition
from trainer.lab.synthesis.grid_envs import make_env

TEACHER_SOURCES = ("ppo", "expert")  # PPO from reward, or DAgger from the privileged expert
STAGES = ("teacher", "rollouts", "saliency", "regimes", "masking", "distill", "finetune",
          "graph", "evaluate", "figures")


@dataclass
class SynthConfig:
    """Everything a run depends on (written to the manifest)."""

    env: str
    out: str
    teacher: str | None = None
    curriculum: tuple[str, ...] = ()
    teacher_from: str = "ppo"
    expert: str = "explore"
    dagger_iterations: int = 6
    expert_ppo_steps: int = 0
    k: int | str = "auto"
    teacher_steps: int = 200_000
    rollout_steps: int = 20_000
    finetune_steps: int = 50_000
    horizon: int = 10
    seed: int = 0
    condition: str = "saliency"
    mask_episodes: int = 20
    eval_episodes: int = 50
    distill_updates: int = 1500
    specialist_data: str = "regimes"  # or "calls": the frames the router's calls run them on
    pretrain_values: bool = True  # value heads regress the teacher's return to go
    imitation: float = 0.1
    load_balance: float = 0.01
    rollout_size: int = 1024
    trust_pickle: bool = False  # --teacher may be an SB3 .zip (a pickle)

    def validate(self) -> SynthConfig:
        """ValueError naming the field, the value and the limit."""
        regimes.check_k(self.k)
        condition(self.condition)
        if self.specialist_data not in SPECIALIST_DATA:
            raise ValueError(f"--specialist-data={self.specialist_data!r}: not one of "
                             f"{', '.join(SPECIALIST_DATA)}")
        if self.teacher_from not in TEACHER_SOURCES:
            raise ValueError(f"--teacher-from={self.teacher_from!r}: not one of "
                             f"{', '.join(TEACHER_SOURCES)}")
        if self.teacher_from == "expert":
            from trainer.lab.synthesis.expert import check_view

            check_view(self.expert)
            if self.teacher:
                raise ValueError("--teacher and --teacher-from=expert exclude each other "
                                 "(a given teacher is copied, not trained)")
        for name in ("teacher_steps", "rollout_steps", "horizon", "eval_episodes",
                     "distill_updates", "rollout_size", "dagger_iterations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} is below the limit 1")
        for name in ("finetune_steps", "mask_episodes", "seed", "expert_ppo_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}={getattr(self, name)} is below the limit 0")
        for name in ("imitation", "load_balance"):
            if not 0 <= getattr(self, name) <= 10:
                raise ValueError(f"{name}={getattr(self, name)} is outside the range [0, 10]")
        return self


@dataclass
class Run:
    """A run directory and the state stages share."""

    cfg: SynthConfig
    dir: Path
    log: Callable[[str], None] = print
    _teacher: Any = None
    times: dict[str, float] = field(default_factory=dict)

    @property
    def cond(self) -> Condition:
        """The run's condition (how regimes are derived)."""
        return condition(self.cfg.condition)

    def path(self, name: str) -> Path:
        """An artefact's path in the run directory."""
        return self.dir / name

    def teacher(self) -> Any:
        """The run's teacher (loaded once from ``teacher.json`` + ``teacher.safetensors``)."""
        if self._teacher is None:
            from trainer.lab.synthesis.teacher import load_teacher

            self._teacher = load_teacher(self.path("teacher.json"), self.cfg.env)
        return self._teacher

    def data(self) -> dict[str, np.ndarray]:
        """The rollout dataset."""
        return rollouts.load(self.path("rollouts.npz"))

    def n_actions(self) -> int:
        """The environment's number of discrete actions."""
        from trainer.lab.synthesis.grid_envs import n_actions

        return n_actions(self.cfg.env)

    def k(self) -> int:
        """Units in the graph: the regimes' K, or 1 for a monolithic student."""
        return 1 if self.cond.method == "monolithic" else int(self.json("regimes.json")["k"])

    def json(self, name: str) -> dict[str, Any]:
        """A JSON artefact."""
        return json.loads(self.path(name).read_text())

    def write_json(self, name: str, doc: dict[str, Any]) -> None:
        """Write a JSON artefact."""
        self.path(name).write_text(json.dumps(doc, indent=2, default=_plain) + "\n")


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


# ---------------------------------------------------------------------- stages


def stage_teacher(run: Run) -> dict[str, Any]:
    """Train the teacher (or copy and check ``--teacher``)."""
    cfg = run.cfg
    dest = run.path("teacher.zip")
    if cfg.teacher:
        from trainer.lab.synthesis.teacher import load_teacher
        from trainer.library.run_files import save_policy

        # refuses a wrong file; the run keeps it as JSON + safetensors
        save_policy(load_teacher(cfg.teacher, cfg.env, cfg.trust_pickle).model, dest)
        return {"source": str(cfg.teacher), "trained_steps": 0}
    if cfg.teacher_from == "expert":
        from trainer.lab.synthesis.dagger import DaggerConfig, train_dagger

        dcfg = DaggerConfig(steps=cfg.teacher_steps, iterations=cfg.dagger_iterations,
                            view=cfg.expert, ppo_steps=cfg.expert_ppo_steps, seed=cfg.seed)
        doc = train_dagger(cfg.env, dcfg, dest, run.log)
        run.write_json("dagger.json", {"config": asdict(dcfg), **doc})
        return {"source": f"expert ({cfg.expert}) by DAgger", "trained_steps": cfg.teacher_steps,
                "dagger_success_pct": doc["history"][-1]["success_pct"],
                "expert_success_pct": doc["expert_success_pct"],
                "ppo_steps": cfg.expert_ppo_steps}
    from stable_baselines3.common.callbacks import BaseCallback

    from trainer.lab.synthesis.teacher import train_teacher

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next = 0.1

        def _on_step(self) -> bool:
            done = self.num_timesteps / cfg.teacher_steps
            if done >= self.next:
                self.next += 0.1
                rets = [e["r"] for e in self.model.ep_info_buffer]
                sr = 100.0 * np.mean([r > 0 for r in rets]) if rets else float("nan")
                run.log(f"    teacher {self.num_timesteps}/{cfg.teacher_steps} steps, "
                        f"success {sr:.0f}% (last {len(rets)} episodes)")
            return True

    for name in cfg.curriculum:
        make_env(name).close()
    train_teacher(cfg.env, cfg.teacher_steps, cfg.seed, dest, Progress(),
                  curriculum=tuple(cfg.curriculum))
    return {"source": "trained", "trained_steps": cfg.teacher_steps,
            "curriculum": list(cfg.curriculum)}


def stage_rollouts(run: Run) -> dict[str, Any]:
    """Roll the teacher out and record the dataset."""
    data = rollouts.collect(run.teacher(), run.cfg.env, run.cfg.rollout_steps, run.cfg.seed)
    rollouts.save(data, run.path("rollouts.npz"))
    return {"steps": int(len(data["actions"])), "episodes": int(len(data["ep_return"])),
            "teacher_success_pct": 100.0 * float(data["ep_success"].mean()),
            "teacher_return": float(data["ep_return"].mean())}


def stage_saliency(run: Run) -> dict[str, Any]:
    """Saliency map of every recorded step."""
    from trainer.lab.synthesis.saliency import saliency

    data = run.data()
    maps = saliency(run.teacher(), data["obs"], data["actions"])
    np.savez_compressed(run.path("saliency.npz"), saliency=maps)
    return {"frames": int(len(maps)), "mean": float(maps.mean())}


def stage_regimes(run: Run) -> dict[str, Any]:
    """Embed, cluster (or segment) and smooth; regime statistics."""
    cfg, cond = run.cfg, run.cond
    data = run.data()
    with np.load(run.path("saliency.npz")) as f:
        sal = f["saliency"]
    feature = {"saliency": sal, "obs": data["obs"].astype(np.float32),
               "hidden": data["hidden"]}[cond.feature]
    method = "kmeans" if cond.method == "monolithic" else cond.method
    reg = regimes.discover(feature, data["episode"], cfg.k, cfg.seed, method=method,
                           smoothing=cond.smoothing)
    np.savez_compressed(run.path("regimes.npz"), raw=reg.raw, smoothed=reg.smoothed,
                        embedding=reg.embedding)
    flicker = float(np.mean(reg.raw[1:] != reg.raw[:-1]))
    doc = {"k": reg.k, "selected_by": "silhouette" if cfg.k == "auto" and method == "kmeans"
           else "given", "condition": cond.name, "feature": cond.feature, "method": method,
           "smoothing": {"enabled": cond.smoothing, "window": regimes.WINDOW,
                         "min_segment": regimes.MIN_SEGMENT},
           "pca": {"variance": regimes.VARIANCE, "components": reg.components,
                   "explained": reg.explained},
           "silhouette": {str(k): s for k, s in reg.silhouette.items()},
           "switch_rate_raw": flicker,
           "switch_rate_smoothed": float(np.mean(reg.smoothed[1:] != reg.smoothed[:-1])),
           "regimes": regimes.statistics(reg, data["actions"], data["t"], data["episode"])}
    run.write_json("regimes.json", doc)
    return {"k": reg.k, "silhouette": reg.silhouette.get(reg.k), "components": reg.components}


def stage_masking(run: Run) -> dict[str, Any]:
    """Top-saliency vs random masking on held-out episodes."""
    from trainer.lab.synthesis.masking import validate

    cfg = run.cfg
    if cfg.mask_episodes == 0:
        doc: dict[str, Any] = {"skipped": True}
    else:
        doc = validate(run.teacher(), cfg.env, cfg.mask_episodes, cfg.seed + 1_000_000)
    run.write_json("masking.json", doc)
    return doc


def stage_distill(run: Run) -> dict[str, Any]:
    """Pretrain specialists (KL) and router (cross-entropy), or a monolithic student."""
    import torch

    from trainer.lab.synthesis.graph_nets import matched_hidden, param_count
    from trainer.lab.synthesis.unit_pretraining import (
        PretrainConfig,
        call_labels,
        distill_specialists,
        predict_regimes,
        train_router,
    )
    from trainer.library.routing.nets import GridActorCritic

    cfg, cond = run.cfg, run.cond
    data = run.data()
    with np.load(run.path("regimes.npz")) as f:
        labels = f["smoothed"]
    n_act = int(data["teacher_logp"].shape[1])
    k_reg = int(run.json("regimes.json")["k"])
    dcfg = PretrainConfig(updates=cfg.distill_updates, lr=cond.distill_lr, seed=cfg.seed)
    pool = k_reg * param_count(GridActorCritic(n_act)) + param_count(GridActorCritic(k_reg))
    torch.manual_seed(cfg.seed)  # initial weights independent of what ran before
    if cond.method == "monolithic":
        hidden = matched_hidden(pool, n_act)
        experts = [GridActorCritic(n_act, hidden)]
        labels = np.zeros_like(labels)
        router = GridActorCritic(1)
    else:
        hidden = 64
        experts = [GridActorCritic(n_act) for _ in range(k_reg)]
        router = GridActorCritic(k_reg)
    from trainer.library.routing.ppo import PPOConfig

    gamma = PPOConfig().gamma  # the fine-tuning's discount, so the critics start on its scale
    returns = (rollouts.returns_to_go(data["rewards"], data["episode"], gamma)
               if cfg.pretrain_values else None)
    acc = train_router(router, data["obs"], labels, dcfg, returns)
    specialist_labels = labels
    if cfg.specialist_data == "calls" and cond.method != "monolithic":
        specialist_labels = call_labels(predict_regimes(router, data["obs"]), data["t"],
                                        cfg.horizon)
    kls = distill_specialists(experts, data["obs"], data["teacher_logp"], specialist_labels,
                              dcfg, returns)
    units = run.path("units")
    units.mkdir(exist_ok=True)
    for i, net in enumerate(experts):
        export.save_net(net, units / f"expert{i}.safetensors")
    export.save_net(router, units / "router.safetensors")
    doc = {"k": len(experts), "hidden": hidden, "kl": kls, "router_accuracy": acc,
           "params_experts": sum(param_count(n) for n in experts),
           "params_units": sum(param_count(n) for n in experts) + param_count(router),
           "params_pool": pool, "updates": dcfg.updates, "lr": dcfg.lr,
           "weighting": "inverse-frequency sampling", "specialist_data": cfg.specialist_data,
           "value_pretraining": f"teacher's discounted return to go (gamma {gamma:g})"
           if cfg.pretrain_values else "none",
           "specialist_frames_pct": [round(100 * float(np.mean(specialist_labels == i)), 1)
                                     for i in range(len(experts))]}
    run.write_json("units/distill.json", doc)
    return {"k": len(experts), "kl": kls, "router_accuracy": acc}


def _routing(run: Run, trained: bool) -> Any:
    from dataclasses import replace

    from trainer.lab.synthesis.finetune import LoadBalance, SynthRouting
    from trainer.library.routing.hard import HardConfig
    from trainer.library.routing.ppo import PPOConfig

    cfg = run.cfg
    meta = run.json("units/distill.json")
    k, hidden = int(meta["k"]), int(meta["hidden"])
    n_act = run.n_actions()
    where = run.dir if trained else run.path("units")
    experts = [export.load_net(where / f"expert{i}.safetensors", n_act, hidden) for i in range(k)]
    router = export.load_net(where / "router.safetensors", k)
    hcfg = HardConfig(k=k, horizon=cfg.horizon, steps=cfg.finetune_steps,
                      n_steps=cfg.rollout_size, anti_collapse=LoadBalance(cfg.load_balance),
                      seed=cfg.seed, ppo=replace(PPOConfig(), lr=run.cond.finetune_lr))
    return SynthRouting(lambda: make_env(cfg.env), hcfg, router, experts, run.teacher(),
                        imitation=cfg.imitation)


def stage_finetune(run: Run) -> dict[str, Any]:
    """PPO fine-tuning of the whole graph through the engine."""
    cfg = run.cfg
    routing = _routing(run, trained=False)

    def progress(stats: dict[str, float]) -> None:
        run.log(f"    fine-tune {int(stats['steps'])}/{cfg.finetune_steps} steps, mean return "
                f"{stats['mean_return']:.3f} (last 20 episodes)")

    if cfg.finetune_steps > 0:
        routing.train(progress)
    for i, net in enumerate(routing.expert_nets):
        export.save_net(net, run.path(f"expert{i}.safetensors"))
    export.save_net(routing.router_net, run.path("router.safetensors"))
    run.write_json("finetune.json", {"steps": cfg.finetune_steps, "horizon": cfg.horizon,
                                     "imitation": cfg.imitation,
                                     "load_balance": cfg.load_balance,
                                     "history": routing.history})
    last = routing.history[-1]["mean_return"] if routing.history else None
    return {"steps": cfg.finetune_steps, "last_mean_return": last}


def stage_graph(run: Run) -> dict[str, Any]:
    """Write ``graph.toml``."""
    meta = run.json("units/distill.json")
    path = export.write_graph(run.dir, run.cfg.env, int(meta["k"]), run.n_actions(),
                              run.cfg.horizon, int(meta["hidden"]))
    return {"graph": str(path)}


def stage_evaluate(run: Run) -> dict[str, Any]:
    """Run the written graph through the engine; metrics, trace and timeline."""
    from trainer.lab.synthesis.finetune import graph_metrics
    from trainer.library.graph.call_trace import plot_timeline
    from trainer.library.routing.hard import specialist_names

    cfg = run.cfg
    returns, events = export.run_graph(run.path("graph.toml"), cfg.eval_episodes,
                                       cfg.seed + 2_000_000, run.path("trace.jsonl"))
    doc = graph_metrics(returns, events, specialist_names(run.k()))
    doc["teacher_success_pct"] = 100.0 * float(run.data()["ep_success"].mean())
    run.write_json("eval.json", doc)
    first = [ev for ev in events if ev["episode"] < 3]
    plot_timeline(first, run.path("timeline.png"),
                  title=f"{cfg.env}: active unit per step (first 3 evaluation episodes)")
    return {k: doc[k] for k in ("success_pct", "return", "entropy", "collapse")}


def stage_figures(run: Run) -> dict[str, Any]:
    """Saliency maps per regime, PCA projection, label strips."""
    from trainer.lab.synthesis import plots

    data = run.data()
    with np.load(run.path("saliency.npz")) as f:
        sal = f["saliency"]
    with np.load(run.path("regimes.npz")) as f:
        raw, smoothed, emb = f["raw"], f["smoothed"], f["embedding"]
    k = int(run.json("regimes.json")["k"])
    plots.saliency_maps(sal, smoothed, k, run.path("saliency_maps.png"))
    plots.pca_projection(emb, smoothed, run.path("pca.png"))
    plots.regime_labels(raw, smoothed, data["episode"], k, run.path("labels.png"))
    return {"figures": ["saliency_maps.png", "pca.png", "labels.png", "timeline.png"]}


ARTEFACTS: dict[str, tuple[str, ...]] = {
    "teacher": ("teacher.json", "teacher.safetensors"),
    "rollouts": ("rollouts.npz",),
    "saliency": ("saliency.npz",),
    "regimes": ("regimes.npz", "regimes.json"),
    "masking": ("masking.json",),
    "distill": ("units/distill.json", "units/router.safetensors"),
    "finetune": ("finetune.json", "router.safetensors"),
    "graph": ("graph.toml",),
    "evaluate": ("eval.json", "trace.jsonl", "timeline.png"),
    "figures": ("saliency_maps.png", "pca.png", "labels.png"),
}
RUNNERS: dict[str, Callable[[Run], dict[str, Any]]] = {
    "teacher": stage_teacher, "rollouts": stage_rollouts, "saliency": stage_saliency,
    "regimes": stage_regimes, "masking": stage_masking, "distill": stage_distill,
    "finetune": stage_finetune, "graph": stage_graph, "evaluate": stage_evaluate,
    "figures": stage_figures,
}


def synthesise(cfg: SynthConfig, log: Callable[[str], None] = print) -> Run:
    """Run every stage not yet done in ``cfg.out``; returns the Run (``times``: seconds).

    Sets torch to one thread: the networks are tiny and batch-of-one inference is an order of
    magnitude faster single-threaded (0.2 vs 3 ms a forward pass on the 2-core reference box).
    """
    import torch

    cfg.validate()
    torch.set_num_threads(1)
    for name in (*cfg.curriculum, cfg.env):  # one clear line for an unusable environment
        make_env(name).close()
    if cfg.teacher_from == "expert":
        from trainer.lab.synthesis.expert import task_kind

        env = make_env(cfg.env)
        try:
            task_kind(env)
        finally:
            env.close()
    if cfg.teacher:
        from trainer.lab.synthesis.teacher import load_teacher

        load_teacher(cfg.teacher, cfg.env, cfg.trust_pickle)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    run = Run(cfg, out, log)
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.setdefault("stages", {})
    manifest["config"] = asdict(cfg)
    manifest_path.write_text(json.dumps(manifest, indent=2, default=_plain) + "\n")
    for i, name in enumerate(STAGES, 1):
        files = ARTEFACTS[name]
        if all((out / f).exists() for f in files):
            log(f"[{i}/{len(STAGES)}] {name}: artefacts present, skipped")
            run.times[name] = 0.0
            continue
        log(f"[{i}/{len(STAGES)}] {name} ...")
        t0 = time.perf_counter()
        summary = RUNNERS[name](run)
        seconds = time.perf_counter() - t0
        run.times[name] = seconds
        manifest["stages"][name] = {"seconds": seconds, "artefacts": list(files),
                                    "summary": summary}
        manifest_path.write_text(json.dumps(manifest, indent=2, default=_plain) + "\n")
        log(f"[{i}/{len(STAGES)}] {name}: {seconds:.1f} s  {_brief(summary)}")
    return run


def _brief(summary: dict[str, Any]) -> str:
    parts = []
    for k, v in summary.items():
        if isinstance(v, float):
            parts.append(f"{k}={v:.3g}")
        elif isinstance(v, int | str):
            parts.append(f"{k}={v}")
    return ", ".join(parts[:6])
