"""Shared by the graph-synthesis benchmarks (thesis Tables 5.3-5.6): run directories, condition
runs over fine-tuning seeds, mean +- std, result files.

Run directories live under bench/results/runs/graph_synth/ (ignored by git). A *base* run per
environment trains the teacher and computes rollouts and saliency once; every condition run
starts from copies of those artefacts, and its seeds > 0 also copy the seed-0 regimes and
pretrained units, so that seeds vary only fine-tuning (and evaluation episodes).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, machine  # noqa: E402

from trainer.lab.synthesis.baselines import SPECIALIST_DATA  # noqa: E402
from trainer.lab.synthesis.pipeline import SynthConfig, synthesise  # noqa: E402

RUNS = RESULTS / "runs" / "graph_synth"
SHARED = ("teacher.json", "teacher.safetensors", "rollouts.npz", "saliency.npz", "masking.json")
PER_CONDITION = ("regimes.npz", "regimes.json", "units")


# `pinfactory graph synth` options a condition run may take away from their defaults
VARIANT_DEFAULTS: dict[str, Any] = {"specialist_data": "regimes", "pretrain_values": True,
                                    "load_balance": 0.01}


def add_variant_options(p: argparse.ArgumentParser) -> None:
    """The variant options (`pinfactory graph synth`'s) on a bench's command line."""
    p.add_argument("--specialist-data", choices=SPECIALIST_DATA, default="regimes",
                   help="what the specialists are distilled on (pinfactory graph synth's option)")
    p.add_argument("--no-pretrain-values", dest="pretrain_values", action="store_false",
                   help="fine-tune from untrained value heads (pinfactory graph synth's option)")
    p.add_argument("--load-balance", type=float, default=0.01,
                   help="the router's load-balancing coefficient (pinfactory graph synth's option)")


def variant(args: argparse.Namespace) -> dict[str, Any]:
    """The variant options of parsed bench arguments, as `condition_runs` keywords."""
    return {k: getattr(args, k) for k in VARIANT_DEFAULTS}


def variant_suffix(specialist_data: str = "regimes", pretrain_values: bool = True,
                   load_balance: float = 0.01) -> str:
    """The name suffix of a variant: ``_calls``, ``_novalues``, ``_lbX`` for each option away
    from its default, in that order (empty for the defaults)."""
    return (("" if specialist_data == "regimes" else f"_{specialist_data}")
            + ("" if pretrain_values else "_novalues")
            + ("" if load_balance == 0.01 else f"_lb{load_balance:g}"))


def variant_label(specialist_data: str = "regimes", pretrain_values: bool = True,
                  load_balance: float = 0.01) -> str:
    """A table title's words for a variant (empty for the defaults)."""
    return (("" if specialist_data == "regimes" else ", specialists on the router's calls")
            + ("" if pretrain_values else ", value heads not pretrained")
            + ("" if load_balance == 0.01 else f", load balance {load_balance:g}"))


def tag(env_id: str) -> str:
    """``MiniGrid-KeyCorridorS3R3-v0`` -> ``keycorridors3r3``."""
    return env_id.removeprefix("MiniGrid-").rsplit("-v", 1)[0].replace("-", "").lower()


def base_run(env_id: str, teacher_steps: int, rollout_steps: int, finetune_steps: int,
             mask_episodes: int = 20, eval_episodes: int = 50, k: int | str = "auto",
             base: str = "base", curriculum: tuple[str, ...] = (), teacher_from: str = "ppo",
             expert: str = "explore", dagger_iterations: int = 6) -> Path:
    """The saliency pipeline at seed 0 (teacher trained here unless already in the dir):
    PPO from reward, or with ``teacher_from="expert"`` DAgger from the privileged expert."""
    out = RUNS / tag(env_id) / base
    synthesise(SynthConfig(env=env_id, out=str(out), k=k, teacher_steps=teacher_steps,
                           curriculum=curriculum, teacher_from=teacher_from, expert=expert,
                           dagger_iterations=dagger_iterations,
                           rollout_steps=rollout_steps, finetune_steps=finetune_steps,
                           mask_episodes=mask_episodes, eval_episodes=eval_episodes),
               log=_log)
    return out


def condition_runs(env_id: str, condition: str, seeds: int, *, k: int | str, horizon: int,
                   finetune_steps: int, eval_episodes: int, base_name: str = "base",
                   specialist_data: str = "regimes", pretrain_values: bool = True,
                   load_balance: float = 0.01) -> list[dict[str, Any]]:
    """``seeds`` fine-tuning seeds of one condition; each seed's eval.json plus its times."""
    base = RUNS / tag(env_id) / base_name
    root = RUNS / tag(env_id) / (f"{base_name}-{condition}_k{k}_h{horizon}_f{finetune_steps}"
                                 + variant_suffix(specialist_data, pretrain_values, load_balance))
    results = []
    for seed in range(seeds):
        out = root / f"s{seed}"
        out.mkdir(parents=True, exist_ok=True)
        for name in SHARED:
            if not (out / name).exists():
                shutil.copyfile(base / name, out / name)
        if seed > 0:
            for name in PER_CONDITION:
                src, dst = root / "s0" / name, out / name
                if src.is_dir() and not dst.exists():
                    shutil.copytree(src, dst)
                elif src.is_file() and not dst.exists():
                    shutil.copyfile(src, dst)
        t0 = time.perf_counter()
        run = synthesise(SynthConfig(env=env_id, out=str(out), k=k, horizon=horizon,
                                     seed=seed, condition=condition,
                                     finetune_steps=finetune_steps,
                                     eval_episodes=eval_episodes,
                                     specialist_data=specialist_data,
                                     pretrain_values=pretrain_values,
                                     load_balance=load_balance), log=_log)
        doc = run.json("eval.json")
        doc.update(seed=seed, k=run.k(), seconds=time.perf_counter() - t0,
                   stage_seconds=run.times)
        results.append(doc)
        _log(f"  {condition} seed {seed}: success {doc['success_pct']:.1f}%, "
             f"return {doc['return']:.3f}, entropy {doc['entropy']:.3f}, "
             f"collapse {doc['collapse']:.2f}")
    return results


def mean_std(results: list[dict[str, Any]], key: str) -> tuple[float, float]:
    """Mean and (population) std of ``key`` over seeds."""
    v = np.asarray([r[key] for r in results], dtype=np.float64)
    return float(v.mean()), float(v.std())


def pm(results: list[dict[str, Any]], key: str, fmt: str = ".1f") -> str:
    """``mean +- std`` (just the value for one seed)."""
    m, s = mean_std(results, key)
    return f"{m:{fmt}}" if len(results) == 1 else f"{m:{fmt}} ± {s:{fmt}}"


def write(name: str, doc: dict[str, Any], md: str) -> None:
    """bench/results/NAME.json and NAME.md, with the machine."""
    doc = {"machine": machine(), **doc}
    (RESULTS / f"{name}.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    (RESULTS / f"{name}.md").write_text(md + "\n")
    print(md)
    print(f"wrote {RESULTS / name}.json and .md")


def _log(line: str) -> None:
    print(line, flush=True)
