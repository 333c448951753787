"""The diversity-generalisation study (thesis §6.5): k-fold cross-validation over a family's
variants, training sets of several sizes, improvement over random on held-out variants.

Protocol, per fold ``f`` (the held-out variants) and training-set size ``s``:

1. the training set is the first ``s`` of the other folds' variants in one shuffled order (so
   the smaller training sets are subsets of the larger ones);
2. `seed_transitions` privileged transitions per training variant
   (`trainer.lab.craft.privileged_rollouts.record_rollouts`) seed the replay, kept for good;
3. `pretrain_updates` gradient steps on that replay alone (TD loss only);
4. online training over a curriculum cycling through the training variants, `steps_per_env`
   steps on each before rotating. With ``budget="equal"`` (the default) every size gets
   `online_steps`, so the sizes differ only in diversity; with ``budget="per-env"`` a run of
   ``s`` variants gets ``s * steps_per_env`` (the thesis's protocol, 10,000 steps per
   environment), so the budget grows with the diversity and the two are not separated. A
   per-environment run's epsilon schedule (``dqn["eps_anneal_steps"]``, given for the largest
   size) is scaled to its own budget;
5. on every held-out variant, `eval_episodes` episodes of the greedy policy and as many of a
   uniform random policy, on the same episode seeds; the score is the percentage change in
   mean episode length, ``100 (L_trained / L_random - 1)``.

Every size of a fold starts from the same initial network. With `control` (the default) that
network, untrained and greedy, is also scored on the held-out fold: a near-constant greedy
policy can outlast uniform random play on its own (in Tetris, random play hard-drops a fifth
of the time), so ``vs_control`` (trained against untrained, same formula) is what the
training itself added.

Statistics: a variant's 95% interval is the delta method's for the ratio of two independent
means (``Var(T/R) ~ s_T^2 / (n R^2) + T^2 s_R^2 / (n R^4)``, normal quantile); a split's (or a
size's, pooled over folds) mean improvement has a Student-t 95% interval over its variants;
"improving" is an improvement above zero.

`run_study` writes ``study.json`` (format ``pinfactory-craft-study``), the two figures
(``split.png``: one split's per-variant bars with their intervals, the mean line and its band;
``scaling.png``: mean improvement against training-set size with 95% intervals) and each run's
policy (safetensors + JSON, `trainer.lab.craft.dqn.save_agent`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from trainer.lab.craft.dqn import (
    N_ACTIONS,
    DQNAgent,
    DQNConfig,
    save_agent,
    seed_replay,
    train_online,
    unflatten_action,
)
from trainer.lab.craft.interface import MAX_STEPS, Family, PrivilegedPolicy
from trainer.lab.craft.replay import PrioritizedReplay

FORMAT = "pinfactory-craft-study"
VERSION = 1
Z95 = 1.959963984540054


@dataclass
class Variant:
    """One environment of the study: how to build it and (for seeding) its privileged agent."""

    id: str
    make_env: Callable[[], gym.Env]
    make_policy: Callable[[], PrivilegedPolicy] | None = None
    family: str = ""
    rollouts: Path | None = None  #: a `craft rollouts` folder of this variant, if recorded


def family_variant(variant_id: str, family: Family, params: Mapping[str, Any]) -> Variant:
    """A `Variant` of a procedural family with parameters `params`."""
    p = dict(params)
    return Variant(variant_id, lambda: family.make_env(p), lambda: family.privileged_policy(p),
                   getattr(family, "name", ""))


def load_variants(directory: Path, ids: Sequence[str] | None = None) -> list[Variant]:
    """The variants of a `craft generate` folder: the ids of ``validation.json``'s accepted
    candidates where that file exists (else every candidate folder), or `ids`; each with its
    ``DIR/rollouts/<id>/`` where `craft rollouts` recorded one."""
    from trainer.lab.craft.candidates import candidate_folders, read_candidate

    directory = Path(directory)
    if ids is None:
        if (directory / "validation.json").is_file():
            from trainer.lab.craft.validation import accepted_ids

            ids = accepted_ids(directory)
        else:
            ids = [p.name for p in candidate_folders(directory)]
    if not ids:
        raise ValueError(f"{directory}: no candidates (accepted ones, where validation.json "
                         "exists)")
    variants = []
    for i in ids:
        v = candidate_variant(read_candidate(directory / i))
        recorded = directory / "rollouts" / i
        if (recorded / "manifest.json").is_file():
            v.rollouts = recorded
        variants.append(v)
    return variants


def candidate_variant(candidate: Any) -> Variant:
    """The `Variant` of a family candidate read by `trainer.lab.craft.candidates.read_candidate`
    (a ValueError for a code candidate)."""
    if candidate.source == "family":
        from trainer.lab.craft.families import FAMILIES

        if candidate.family not in FAMILIES:
            raise ValueError(f"candidate {candidate.id}: family {candidate.family!r} is not one "
                             f"of {', '.join(sorted(FAMILIES))}")
        return family_variant(candidate.id, FAMILIES[candidate.family], candidate.params)
    raise ValueError(f"candidate {candidate.id}: source {candidate.source!r}; the study trains "
                     "in this process and so runs on family candidates only (generated code "
                     "runs only inside the validation sandbox)")


BUDGETS = ("equal", "per-env")


@dataclass
class StudyConfig:
    """The study's budgets and settings (see the module doc)."""

    folds: int = 3
    sizes: tuple[int, ...] = (2, 6)
    steps_per_env: int = 500
    online_steps: int | None = None  # None: steps_per_env * max(sizes)
    budget: str = "equal"  # or "per-env": a run's online steps = its size * steps_per_env
    pretrain_updates: int = 200
    seed_transitions: int = 200
    eval_episodes: int = 10
    eval_epsilon: float = 0.0
    control: bool = True
    encoder: str = "miniconv"
    seed: int = 0
    dqn: dict[str, Any] = field(default_factory=dict)

    @property
    def total_online_steps(self) -> int:
        """The largest size's online steps."""
        return self.online_steps_for(max(self.sizes))

    def online_steps_for(self, size: int) -> int:
        """Online steps of a run on `size` training variants."""
        if self.budget == "per-env":
            return self.steps_per_env * size
        return self.online_steps if self.online_steps is not None \
            else self.steps_per_env * max(self.sizes)

    def dqn_for(self, size: int) -> dict[str, Any]:
        """`dqn` for a run on `size` variants: under the per-environment budget its epsilon
        schedule is the largest size's, scaled to this run's share of the steps."""
        dqn = dict(self.dqn)
        if self.budget == "per-env" and "eps_anneal_steps" in dqn:
            dqn["eps_anneal_steps"] = max(1, round(dqn["eps_anneal_steps"] * size
                                                   / max(self.sizes)))
        return dqn

    def validate(self, n_variants: int | None = None) -> None:
        """One ValueError naming the first bad field, its value and its limit."""
        if self.folds < 2:
            raise ValueError(f"folds = {self.folds}: must be at least 2")
        if self.budget not in BUDGETS:
            raise ValueError(f"budget = {self.budget!r}: must be one of {', '.join(BUDGETS)}")
        if self.budget == "per-env" and self.online_steps is not None:
            raise ValueError(f"online_steps = {self.online_steps}: must be unset with budget "
                             "'per-env' (each run gets its size x steps_per_env)")
        if not self.sizes or any(s < 1 for s in self.sizes):
            raise ValueError(f"sizes = {list(self.sizes)}: must be positive integers")
        for name in ("steps_per_env", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)}: must be at least 1")
        for name in ("pretrain_updates", "seed_transitions", "total_online_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be at least 0")
        if not 0.0 <= self.eval_epsilon <= 1.0:
            raise ValueError(f"eval_epsilon = {self.eval_epsilon}: must be within [0, 1]")
        if self.pretrain_updates and not self.seed_transitions:
            raise ValueError("pretrain_updates > 0 needs seed_transitions > 0 (it samples only "
                             "the seeded replay)")
        if n_variants is not None:
            if self.folds > n_variants:
                raise ValueError(f"folds = {self.folds}: more than the {n_variants} variants")
            pool = n_variants - math.ceil(n_variants / self.folds)
            if max(self.sizes) > pool:
                raise ValueError(f"sizes: {max(self.sizes)} is more than the {pool} variants "
                                 f"outside the largest fold ({n_variants} variants, "
                                 f"{self.folds} folds)")
        DQNConfig.from_dict({**self.dqn, "encoder": self.encoder})


# --------------------------------------------------------------------------- folds and sets


def assign_folds(ids: Sequence[str], k: int, seed: int) -> list[list[str]]:
    """`ids` shuffled by `seed` and cut into `k` folds of near-equal size (disjoint, covering)."""
    if k < 2 or k > len(ids):
        raise ValueError(f"folds = {k}: must be within 2..{len(ids)} (the number of variants)")
    if len(set(ids)) != len(ids):
        raise ValueError("variant ids must be unique")
    order = np.random.default_rng(seed).permutation(len(ids))
    return [[ids[i] for i in part] for part in np.array_split(order, k)]


def training_sets(pool: Sequence[str], sizes: Sequence[int], seed: int) -> dict[int, list[str]]:
    """Nested training sets: the first ``s`` of `pool` in one order shuffled by `seed`."""
    order = [pool[i] for i in np.random.default_rng(seed).permutation(len(pool))]
    out = {}
    for s in sizes:
        if not 1 <= s <= len(pool):
            raise ValueError(f"training-set size {s}: must be within 1..{len(pool)}")
        out[int(s)] = order[:s]
    return out


# ------------------------------------------------------------------------------- statistics


def improvement(trained: Sequence[float], random: Sequence[float]) -> dict[str, float]:
    """Percentage change of mean episode length, trained vs random, with the delta method's
    95% interval (independent samples; normal quantile)."""
    t = np.asarray(trained, dtype=np.float64)
    r = np.asarray(random, dtype=np.float64)
    if t.size < 1 or r.size < 1:
        raise ValueError("improvement: needs at least one episode of each policy")
    mt, mr = float(t.mean()), float(r.mean())
    if mr <= 0:
        raise ValueError(f"random mean episode length = {mr}: must be positive")
    vt = float(t.var(ddof=1)) / t.size if t.size > 1 else 0.0
    vr = float(r.var(ddof=1)) / r.size if r.size > 1 else 0.0
    ratio = mt / mr
    se = 100.0 * math.sqrt(vt / mr**2 + mt**2 * vr / mr**4)
    pct = 100.0 * (ratio - 1.0)
    return {"pct": pct, "se": se, "lo": pct - Z95 * se, "hi": pct + Z95 * se}


def mean_ci(values: Sequence[float], level: float = 0.95) -> dict[str, float | int | None]:
    """Mean, standard deviation and the Student-t interval of the mean (None for one value)."""
    from scipy.special import stdtrit

    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("mean_ci: no values")
    m = float(v.mean())
    if v.size < 2:
        return {"n": 1, "mean": m, "sd": None, "lo": None, "hi": None}
    sd = float(v.std(ddof=1))
    half = float(stdtrit(v.size - 1, 0.5 + level / 2)) * sd / math.sqrt(v.size)
    return {"n": int(v.size), "mean": m, "sd": sd, "lo": m - half, "hi": m + half}


# ------------------------------------------------------------------------------- evaluation


def episode_lengths(make_env: Callable[[], gym.Env], episodes: int, seed: int,
                    policy: Callable[[np.ndarray], np.ndarray] | None = None,
                    epsilon: float = 0.0, batch: int = 16) -> np.ndarray:
    """Lengths of `episodes` episodes (seeds ``seed + i``), played `batch` at a time in
    lockstep; `policy` maps a stack of observations to flat actions (None: uniform random;
    with `epsilon` a random action replaces the policy's that often)."""
    lengths = np.zeros(episodes, dtype=np.int64)
    for start in range(0, episodes, batch):
        ids = list(range(start, min(start + batch, episodes)))
        envs = [make_env() for _ in ids]
        try:
            obs = {i: e.reset(seed=seed + i)[0] for i, e in zip(ids, envs, strict=True)}
            live = dict(zip(ids, envs, strict=True))
            # each episode's own random stream: its actions do not depend on the batching
            rngs = {i: np.random.default_rng([seed, i, 7919]) for i in ids}
            while live:
                keys = list(live)
                if policy is None:
                    acts = np.array([rngs[i].integers(N_ACTIONS) for i in keys])
                else:
                    acts = np.asarray(policy(np.stack([obs[i] for i in keys])))
                    if epsilon > 0:
                        acts = np.array([rngs[i].integers(N_ACTIONS)
                                         if rngs[i].random() < epsilon else a
                                         for i, a in zip(keys, acts, strict=True)])
                for i, a in zip(keys, acts, strict=True):
                    o, _, term, trunc, _ = live[i].step(unflatten_action(int(a)))
                    lengths[i] += 1
                    if term or trunc or lengths[i] >= MAX_STEPS:
                        del live[i]
                    else:
                        obs[i] = o
        finally:
            for e in envs:
                e.close()
    return lengths


def privileged_transitions(variant: Variant, count: int, seed: int) -> Any:
    """`count` privileged transitions of `variant`
    (`trainer.lab.craft.privileged_rollouts`): the first
    `count` of its recorded rollout folder where that holds enough, else recorded now."""
    from trainer.lab.craft.privileged_rollouts import Transitions, load_rollouts, record_rollouts

    if variant.rollouts is not None:
        t = load_rollouts(variant.rollouts)
        if len(t) >= count:
            return Transitions(t.obs[:count], t.action[:count], t.reward[:count],
                               t.next_obs[:count], t.done[:count], t.truncated[:count])

    if variant.make_policy is None:
        raise ValueError(f"variant {variant.id}: no privileged agent to seed the replay with")
    env = variant.make_env()
    try:
        return record_rollouts(env, variant.make_policy(), count, seed)
    finally:
        env.close()


# ------------------------------------------------------------------------------------ study


def _summary(rows: list[dict[str, Any]], key: str = "improvement_pct") -> dict[str, Any]:
    pct = [r[key] for r in rows]
    return {**mean_ci(pct), "median": float(np.median(pct)),
            "share_improving": float(np.mean([p > 0 for p in pct]))}


def _eval_batch(episodes: int) -> int:
    return max(16, min(episodes, 32))


def _row(vid: str, trained: np.ndarray, rand: np.ndarray,
         control: np.ndarray | None) -> dict[str, Any]:
    imp = improvement(trained, rand)
    row = {"id": vid, "trained_mean": float(trained.mean()),
           "trained_sd": float(trained.std(ddof=1)) if trained.size > 1 else 0.0,
           "random_mean": float(rand.mean()),
           "random_sd": float(rand.std(ddof=1)) if rand.size > 1 else 0.0,
           "episodes": int(trained.size), "improvement_pct": imp["pct"],
           "se": imp["se"], "ci": [imp["lo"], imp["hi"]]}
    if control is not None:
        vs = improvement(trained, control)
        row.update(control_mean=float(control.mean()),
                   control_improvement_pct=improvement(control, rand)["pct"],
                   vs_control_pct=vs["pct"], vs_control_ci=[vs["lo"], vs["hi"]])
    return row


def run_one(variants: Mapping[str, Variant], train_ids: Sequence[str],
            test_ids: Sequence[str], config: StudyConfig, run_seed: int,
            eval_seeds: Mapping[str, int], random_lengths: Mapping[str, np.ndarray],
            rollouts: dict[str, Any], out: Path | None, log: Callable[[str], None],
            control_lengths: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
    """One (fold, size) run: seed, pretrain, train online, evaluate on `test_ids` (the greedy
    policy on each variant's `eval_seeds`, the episode seeds of its `random_lengths` and
    `control_lengths`). `run_seed` fixes the initial network and the run's randomness."""
    t0 = time.perf_counter()
    dqn = DQNConfig.from_dict({**config.dqn_for(len(train_ids)), "encoder": config.encoder,
                               "seed": run_seed})
    agent = DQNAgent(dqn)
    online = config.online_steps_for(len(train_ids))
    capacity = len(train_ids) * config.seed_transitions + min(online, dqn.buffer_size) + 1
    replay = PrioritizedReplay(capacity, dqn.per_alpha)
    seeded = 0
    for k, vid in enumerate(train_ids):
        if config.seed_transitions:
            if vid not in rollouts:
                rollouts[vid] = privileged_transitions(variants[vid], config.seed_transitions,
                                                       config.seed + 1000 + k)
            seeded += seed_replay(replay, rollouts[vid], dqn.n_step, dqn.gamma)
    replay.keep_current()
    t_seed = time.perf_counter()
    losses = agent.pretrain(replay, config.pretrain_updates, log) if seeded else []
    t_pre = time.perf_counter()
    makers = [variants[v].make_env for v in train_ids]
    stats = train_online(agent, replay, makers, online, config.steps_per_env,
                         seed=run_seed + 17, log=log) if online else None
    t_online = time.perf_counter()
    rows = []
    for vid in test_ids:
        trained = episode_lengths(variants[vid].make_env, config.eval_episodes,
                                  eval_seeds[vid], agent.greedy, config.eval_epsilon,
                                  _eval_batch(config.eval_episodes))
        rows.append(_row(vid, trained, random_lengths[vid],
                         control_lengths[vid] if control_lengths is not None else None))
    t_eval = time.perf_counter()
    policy = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        policy = str(save_agent(agent, out / "policy", {"train_ids": list(train_ids)}).name)
    return {"train_ids": list(train_ids), "test_ids": list(test_ids), "seeded": seeded,
            "pretrain_updates": len(losses),
            "pretrain_loss": [float(np.mean(losses[:50])) if losses else None,
                              float(np.mean(losses[-50:])) if losses else None],
            "online_steps": stats.steps if stats else 0,
            "online_updates": stats.updates if stats else 0,
            "online_episodes": stats.episodes if stats else 0,
            "online_mean_length_last": (float(np.mean(stats.episode_lengths[-20:]))
                                        if stats and stats.episode_lengths else None),
            "seconds": {"seed": t_seed - t0, "pretrain": t_pre - t_seed,
                        "online": t_online - t_pre, "eval": t_eval - t_online,
                        "total": t_eval - t0},
            "test": rows, "summary": _summary(rows),
            "vs_control": _summary(rows, "vs_control_pct") if control_lengths else None,
            "policy": policy}


def run_study(variants: Sequence[Variant], config: StudyConfig, out: Path,
              family: str = "", log: Callable[[str], None] = print,
              figures: bool = True) -> dict[str, Any]:
    """The whole study over `variants`; writes ``out/study.json`` (and the figures) and returns
    its document."""
    config.validate(len(variants))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    by_id = {v.id: v for v in variants}
    if len(by_id) != len(variants):
        raise ValueError("variant ids must be unique")
    ids = [v.id for v in variants]
    folds = assign_folds(ids, config.folds, config.seed)
    t0 = time.perf_counter()
    eval_seeds = {vid: config.seed * 100_003 + 50_000 + 1009 * i for i, vid in enumerate(ids)}
    random_lengths = {vid: episode_lengths(by_id[vid].make_env, config.eval_episodes,
                                           eval_seeds[vid], None,
                                           batch=_eval_batch(config.eval_episodes))
                      for vid in ids}
    log(f"random baseline: {len(ids)} variants x {config.eval_episodes} episodes "
        f"({time.perf_counter() - t0:.0f} s)")
    rollouts: dict[str, Any] = {}
    runs = []
    control: dict[str, np.ndarray] = {}
    for f, test_ids in enumerate(folds):
        pool = [v for g, fold in enumerate(folds) if g != f for v in fold]
        sets = training_sets(pool, config.sizes, config.seed + 31 * f)
        # Every size of a fold starts from the same network (a paired comparison); the
        # control is that network untrained, greedy, on the held-out variants.
        fold_seed = config.seed * 7 + 1000 * f
        if config.control:
            t1 = time.perf_counter()
            initial = DQNAgent(DQNConfig.from_dict({**config.dqn, "encoder": config.encoder,
                                                    "seed": fold_seed}))
            for vid in test_ids:
                control[vid] = episode_lengths(by_id[vid].make_env, config.eval_episodes,
                                               eval_seeds[vid], initial.greedy,
                                               config.eval_epsilon,
                                               _eval_batch(config.eval_episodes))
            log(f"fold {f}: untrained-network control on {len(test_ids)} held-out variants "
                f"({time.perf_counter() - t1:.0f} s)")
        for size in sorted(sets):
            log(f"fold {f}, {size} training variants: seeding, pretraining, online training")
            run = run_one(by_id, sets[size], test_ids, config, fold_seed, eval_seeds,
                          random_lengths, rollouts, out / "runs" / f"fold{f}-size{size}", log,
                          control if config.control else None)
            run.update(fold=f, size=size)
            runs.append(run)
            s = run["summary"]
            log(f"fold {f}, size {size}: mean improvement {s['mean']:+.1f}% "
                f"(95% CI {_fmt_ci(s)}), {100 * s['share_improving']:.0f}% improving, "
                f"{run['seconds']['total']:.0f} s")
    by_size = []
    for size in sorted(set(config.sizes)):
        rows = [r for run in runs if run["size"] == size for r in run["test"]]
        by_size.append({"size": size, **_summary(rows),
                        "fold_means": [run["summary"]["mean"] for run in runs
                                       if run["size"] == size],
                        "vs_control": _summary(rows, "vs_control_pct") if control else None})
    doc = {"format": FORMAT, "version": VERSION, "family": family,
           "config": {**asdict(config), "sizes": list(config.sizes),
                      "total_online_steps": config.total_online_steps},
           "statistics": {"per_variant": "delta method, ratio of independent means, normal "
                                         "95% quantile",
                          "mean": "Student-t 95% interval over held-out variants"},
           "variants": ids, "folds": folds,
           "random": {vid: {"mean": float(v.mean()), "sd": float(v.std(ddof=1))
                            if v.size > 1 else 0.0, "episodes": int(v.size)}
                      for vid, v in random_lengths.items()},
           "control": ({vid: {"mean": float(v.mean()), "episodes": int(v.size),
                              "improvement_pct": improvement(v, random_lengths[vid])["pct"]}
                        for vid, v in control.items()} if control else None),
           "control_summary": (mean_ci([improvement(v, random_lengths[vid])["pct"]
                                        for vid, v in control.items()]) if control else None),
           "runs": runs, "by_size": by_size, "seconds": time.perf_counter() - t0}
    (out / "study.json").write_text(json.dumps(doc, indent=2) + "\n")
    if figures:
        plot_split(doc, out / "split.png")
        plot_scaling(doc, out / "scaling.png")
    return doc


def _fmt_ci(s: Mapping[str, Any]) -> str:
    return "n/a" if s.get("lo") is None else f"[{s['lo']:+.1f}, {s['hi']:+.1f}]"


# ---------------------------------------------------------------------------------- figures


def plot_split(doc: Mapping[str, Any], path: Path, fold: int = 0,
               size: int | None = None) -> Path:
    """The thesis's Figure 6.4a: one split's held-out variants, sorted bars of percentage
    improvement with 95% intervals, the mean line and its 95% band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    size = size if size is not None else max(r["size"] for r in doc["runs"])
    run = next(r for r in doc["runs"] if r["fold"] == fold and r["size"] == size)
    rows = sorted(run["test"], key=lambda r: r["improvement_pct"])
    pct = np.array([r["improvement_pct"] for r in rows])
    lo = pct - np.array([r["ci"][0] for r in rows])
    hi = np.array([r["ci"][1] for r in rows]) - pct
    fig, ax = plt.subplots(figsize=(7, max(3.0, 0.28 * len(rows) + 1.5)))
    y = np.arange(len(rows))
    ax.barh(y, pct, color=np.where(pct > 0, "tab:green", "tab:red"), alpha=0.7)
    ax.errorbar(pct, y, xerr=[lo, hi], fmt="none", ecolor="black", elinewidth=0.8, capsize=2)
    s = run["summary"]
    ax.axvline(0, color="grey", lw=0.8)
    ax.axvline(s["mean"], color="tab:blue", lw=1.5, label=f"mean {s['mean']:+.1f}%")
    if s.get("lo") is not None:
        ax.axvspan(s["lo"], s["hi"], color="tab:blue", alpha=0.15,
                   label=f"95% CI [{s['lo']:+.1f}, {s['hi']:+.1f}]")
    ax.set_yticks(y, [r["id"] for r in rows], fontsize=7)
    ax.set_xlabel("improvement in mean episode length over random (%)")
    ax.set_title(f"split {fold}: {len(rows)} held-out variants, {size} training variants")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_scaling(doc: Mapping[str, Any], path: Path) -> Path:
    """The thesis's Figure 6.4b: mean improvement over random against training-set size, over
    all folds' held-out variants, with 95% intervals (each fold's mean as a dot; the
    untrained-network control as a dashed line and band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["by_size"]
    sizes = np.array([r["size"] for r in rows])
    means = np.array([r["mean"] for r in rows])
    err = np.array([[r["mean"] - r["lo"], r["hi"] - r["mean"]] if r.get("lo") is not None
                    else [0.0, 0.0] for r in rows]).T
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(sizes, means, yerr=err, fmt="o-", capsize=4, color="tab:blue",
                label="mean over held-out variants, 95% CI")
    for r in rows:
        ax.scatter([r["size"]] * len(r["fold_means"]), r["fold_means"], s=12, color="grey",
                   alpha=0.7, zorder=3)
    ax.scatter([], [], s=12, color="grey", label="one fold's mean")
    control = doc.get("control_summary")
    if control:
        ax.axhline(control["mean"], color="tab:orange", ls="--", lw=1.2,
                   label=f"untrained network, greedy ({control['mean']:+.0f}%)")
        if control.get("lo") is not None:
            ax.axhspan(control["lo"], control["hi"], color="tab:orange", alpha=0.12)
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xscale("log" if sizes.max() / max(sizes.min(), 1) >= 8 else "linear")
    ax.minorticks_off()
    ax.set_xticks(sizes, [str(s) for s in sizes])
    ax.set_xlabel("training variants")
    ax.set_ylabel("improvement in mean episode length (%)")
    ax.set_title("held-out improvement over random vs training diversity")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
