"""Where the wall time of a pixel training loop goes, per environment step (issue 33, item 2),
with the anchors beside it (item 3).

    .venv/bin/python -m bench.loop_profile [--steps 1024] [--dagger-steps 2000] [--repeats 3]

Profiled, by wrapping the real code paths (instance methods, module functions) for the length
of a run and restoring them after, never by editing the library:

- **pixel PPO** on CartPole as ``pinfactory train`` builds it (`trainer.library.training.
  build_model`: 4 `make_pixel_env` environments in SB3's DummyVecEnv, miniconv-4, PPO with
  n_steps 128, batch 128, 4 epochs), the default preprocess (nearest, whole frame);
- **DAgger distillation** as ``make demo`` runs it (`trainer.lab.distillation.state_distill.
  distill`: linear teacher, area filter on CartPole's crop window, 8 rollout environments, one
  torch thread), at a short budget;
- **pixel SAC** on Hopper as ``pinfactory train --algo sac --task hopper`` builds it (one
  environment rendered by MuJoCo at 84x84 on EGL, replay buffer, SAC's update every step after
  ``learning_starts``, a tenth of a budget this short), on one torch thread (``--hopper-steps
  0`` leaves it out).

Every wrapped call's time is exclusive (a wrapped call inside another is subtracted from it),
so the categories add up to the run's wall time, "other" being what no wrapper covers (Python
glue, SB3's Monitor and callbacks, logging).

Each profile is repeated beside unprofiled runs of the same loop, whose steps/s are the
figures quoted (the wrappers cost a little), at torch's default thread count (the cores) and
at one thread (`pinfactory serve`'s and the distillation's default).

Anchors in the same process: SB3's own ``CnnPolicy`` (NatureCNN) PPO on the same environments,
budget, hyperparameters and seed (steps/s, mean return of the last training episodes); PPO on
SB3's SubprocVecEnv (each of the 4 environments in a worker process); and Gymnasium's
AsyncVectorEnv beside its SyncVectorEnv for the pixel environment alone (random actions,
steps/s).

Writes bench/results/loop_profile.json and bench/results/loop_profile.png (a stacked bar of the
breakdowns).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from bench.common import RESULTS, machine, table, write_result

CATEGORIES = ("physics", "render", "preprocess", "frame stack", "vec-env copies", "buffer",
              "input conversion", "forward (acting)", "forward (update)", "backward",
              "optimiser", "teacher labels", "evaluation", "other")
# what the issue counts as the update's unavoidable compute, plus the environment's own physics
UNAVOIDABLE = ("physics", "forward (update)", "backward", "optimiser")


class Profile:
    """Exclusive wall time per category of the calls wrapped by `wrap`."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[list[float]] = []  # per open call: [children's seconds]
        self._opaque = 0  # inside an "evaluation": nothing nested is split out

    def wrap(self, category: str, fn: Callable[..., Any], opaque: bool = False
             ) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._opaque:
                return fn(*args, **kwargs)
            self._stack.append([0.0])
            self._opaque += opaque
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - t0
                self._opaque -= opaque
                children = self._stack.pop()[0]
                self.seconds[category] += elapsed - children
                self.calls[category] += 1
                if self._stack:
                    self._stack[-1][0] += elapsed

        timed.__wrapped__ = fn  # type: ignore[attr-defined]
        return timed

    def wrap_iter(self, category: str, it: Iterator[Any]) -> Iterator[Any]:
        step = self.wrap(category, lambda: next(it, _END))
        while (item := step()) is not _END:
            yield item


_END = object()


class Patches:
    """Attributes replaced for a run and put back after (`undo`)."""

    def __init__(self) -> None:
        self._saved: list[tuple[Any, str, Any, bool]] = []

    def set(self, owner: Any, name: str, value: Any) -> None:
        own = name in vars(owner) if hasattr(owner, "__dict__") else False
        self._saved.append((owner, name, vars(owner).get(name) if own else None, own))
        setattr(owner, name, value)

    def wrap(self, profile: Profile, category: str, owner: Any, name: str,
             opaque: bool = False) -> None:
        self.set(owner, name, profile.wrap(category, getattr(owner, name), opaque))

    def undo(self) -> None:
        for owner, name, value, own in reversed(self._saved):
            if own:
                setattr(owner, name, value)
            else:
                delattr(owner, name)
        self._saved.clear()


@contextlib.contextmanager
def torch_patches(profile: Profile) -> Iterator[Patches]:
    """The update's torch calls: backward, the optimisers, the uint8 -> float conversions, and
    MiniConv's input copy (pad + channels-last)."""
    import stable_baselines3.common.policies as sb3_policies
    import torch

    import trainer.library.miniconv as miniconv

    p = Patches()
    p.wrap(profile, "backward", torch.Tensor, "backward")
    p.wrap(profile, "input conversion", torch.Tensor, "float")
    p.wrap(profile, "optimiser", torch.optim.Adam, "step")
    p.wrap(profile, "optimiser", torch.optim.Optimizer, "zero_grad")
    p.wrap(profile, "optimiser", torch.nn.utils, "clip_grad_norm_")
    p.wrap(profile, "input conversion", sb3_policies, "preprocess_obs")
    p.wrap(profile, "input conversion", miniconv, "padded_channels_last")
    try:
        yield p
    finally:
        p.undo()


def instrument_env(profile: Profile, p: Patches, env: Any) -> None:
    """One pixel environment (a wrapper chain around CartPole): physics, render, frame stack."""
    from trainer.library.pixel_envs import FrameStack, MujocoPixels, PixelObservation

    layer = env
    while True:
        if isinstance(layer, FrameStack):
            p.wrap(profile, "frame stack", layer, "_stacked")
            p.wrap(profile, "frame stack", layer.frames, "receive")
            p.wrap(profile, "frame stack", layer.frames, "reset")
        if isinstance(layer, PixelObservation) and layer.frames is not None:
            p.wrap(profile, "render", layer.frames, "frame")
        if isinstance(layer, MujocoPixels):
            p.wrap(profile, "render", layer, "observation")
        if not hasattr(layer, "env"):
            break
        layer = layer.env
    p.wrap(profile, "physics", layer, "step")
    p.wrap(profile, "physics", layer, "reset")


@contextlib.contextmanager
def pixel_env_patches(profile: Profile) -> Iterator[Patches]:
    """The area filter (preprocess) and every pixel env made in the run, instrumented."""
    import trainer.library.pixel_envs as pixel_envs

    p = Patches()
    p.wrap(profile, "preprocess", pixel_envs, "area_resize")
    p.wrap(profile, "preprocess", pixel_envs, "apply_luts")
    make = pixel_envs.make_pixel_env

    def made(*args: Any, **kwargs: Any) -> Any:
        env = make(*args, **kwargs)
        instrument_env(profile, p, env)
        return env

    p.set(pixel_envs, "make_pixel_env", made)
    try:
        yield p
    finally:
        p.undo()


def instrument_ppo(profile: Profile, p: Patches, model: Any) -> None:
    """An SB3 on-policy model: vec-env copies, rollout buffer, the policy's forwards."""
    import stable_baselines3.common.on_policy_algorithm as opa

    vec = model.env
    p.wrap(profile, "vec-env copies", vec, "transpose_observations")
    inner = vec.venv
    if hasattr(inner, "_save_obs"):  # DummyVecEnv
        p.wrap(profile, "vec-env copies", inner, "_save_obs")
        p.wrap(profile, "vec-env copies", inner, "_obs_from_buf")
    p.wrap(profile, "vec-env copies", opa, "obs_as_tensor")
    buf = model.rollout_buffer
    p.wrap(profile, "buffer", buf, "add")
    p.wrap(profile, "buffer", buf, "compute_returns_and_advantage")
    get = buf.get
    p.set(buf, "get", lambda *a, **k: profile.wrap_iter("buffer", get(*a, **k)))
    policy = model.policy
    p.wrap(profile, "forward (acting)", policy, "forward")
    p.wrap(profile, "forward (acting)", policy, "predict_values")
    p.wrap(profile, "forward (update)", policy, "evaluate_actions")


def ppo_config(steps: int, seed: int, encoder: str = "miniconv-4") -> Any:
    from trainer.library.training import TrainConfig

    return TrainConfig(algo="ppo", task="cartpole", encoder=encoder, steps=steps, seed=seed,
                       out=tempfile.mkdtemp(prefix="loop-profile-"), tensorboard=False,
                       progress=False)


def ppo_run(steps: int, seed: int, kind: str = "miniconv-4", profile: Profile | None = None
            ) -> dict[str, Any]:
    """One PPO run of `steps` on pixel CartPole: 'miniconv-4' (``pinfactory train``'s model),
    'sb3-cnn' (SB3's own CnnPolicy, same settings otherwise) or 'subproc' (miniconv-4 with the
    environments in SubprocVecEnv workers); ', 1 thread' after any: torch on one thread
    instead of its default. Wall time of ``learn`` only."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from trainer.library import pixel_envs
    from trainer.library.training import algo_class, build_model, final_returns, model_kwargs

    cfg = ppo_config(steps, seed)
    threads = torch.get_num_threads()
    with contextlib.ExitStack() as stack:
        if kind.endswith("1 thread"):
            torch.set_num_threads(1)
            stack.callback(torch.set_num_threads, threads)
        if profile is not None:
            stack.enter_context(pixel_env_patches(profile))
        pre = cfg.preprocess()

        def make() -> Any:
            return pixel_envs.make_pixel_env(cfg.task, preprocess=pre)

        vec_cls = SubprocVecEnv if kind.startswith("subproc") else None
        env = make_vec_env(make, n_envs=cfg.n_envs, seed=cfg.seed, vec_env_cls=vec_cls)
        if kind.startswith("sb3-cnn"):
            kwargs = model_kwargs(cfg, env)
            kwargs.pop("policy_kwargs")
            model = algo_class("ppo")("CnnPolicy", env, **kwargs)
        else:
            model = build_model(cfg, env)
        if profile is not None:
            instrument_ppo(profile, stack.enter_context(Patches_ctx()), model)
            stack.enter_context(torch_patches(profile))
        t0 = time.perf_counter()
        if profile is not None:
            profile.wrap("other", model.learn)(total_timesteps=steps)
        else:
            model.learn(total_timesteps=steps)
        wall = time.perf_counter() - t0
        returns = final_returns(model, 20)
        env.close()
    return {"wall_s": wall, "steps": int(model.num_timesteps),
            "steps_per_second": model.num_timesteps / wall,
            "return_last20": float(np.mean(returns)) if returns else None}


@contextlib.contextmanager
def Patches_ctx() -> Iterator[Patches]:  # noqa: N802  (a context manager named for what it gives)
    p = Patches()
    try:
        yield p
    finally:
        p.undo()


def dagger_run(steps: int, rounds: int, seed: int, profile: Profile | None = None
               ) -> dict[str, Any]:
    """The demo's distillation (`trainer.commands.demo`'s settings) at `steps` labelled frames
    in `rounds` rounds; steps/s of labelled frames over the whole distillation."""
    import trainer.lab.distillation.state_distill as sd
    from trainer.library.training import TrainConfig

    cfg = TrainConfig(algo="ppo", task="cartpole", encoder="miniconv-4", steps=steps, seed=seed,
                      out=tempfile.mkdtemp(prefix="loop-profile-dagger-"), n_envs=4,
                      tensorboard=False, progress=False)
    dcfg = sd.DistillConfig(rounds=rounds, filter="area", crop=True, eval_episodes=3)
    with contextlib.ExitStack() as stack:
        if profile is not None:
            stack.enter_context(pixel_env_patches(profile))
            stack.enter_context(torch_patches(profile))
            p = stack.enter_context(Patches_ctx())
            build = sd.build_model

            def built(*args: Any, **kwargs: Any) -> Any:
                model = build(*args, **kwargs)
                # the policy's (the model itself is pickled by save_run; its policy is not)
                p.wrap(profile, "forward (acting)", model.policy, "predict")
                return model

            p.set(sd, "build_model", built)
            p.wrap(profile, "evaluation", sd, "student_returns", opaque=True)
            p.wrap(profile, "evaluation", sd, "teacher_returns", opaque=True)
            p.wrap(profile, "teacher labels", sd, "teacher_targets")
            p.wrap(profile, "forward (update)", sd, "imitation_and_state_loss")
            p.wrap(profile, "buffer", sd.Dataset, "add")
            p.wrap(profile, "buffer", sd.Dataset, "state_scale")
            init = sd.Dataset.__init__

            def dataset_init(self: Any, *args: Any, **kwargs: Any) -> None:
                init(self, *args, **kwargs)
                self.obs = self.obs.view(TimedGather)
                self.obs.profile = profile

            p.set(sd.Dataset, "__init__", dataset_init)
        t0 = time.perf_counter()
        if profile is not None:
            result = profile.wrap("other", sd.distill)(cfg, dcfg)
        else:
            result = sd.distill(cfg, dcfg)
        wall = time.perf_counter() - t0
    eval_s = profile.seconds.get("evaluation", 0.0) if profile is not None else None
    return {"wall_s": wall, "steps": steps, "steps_per_second": steps / wall,
            "student_return": result.student_return,
            "round_returns": [r.student_return for r in result.rounds],
            "round_seconds": [r.seconds for r in result.rounds],
            "evaluation_s": eval_s}


def sac_run(steps: int, seed: int, profile: Profile | None = None) -> dict[str, Any]:
    """Pixel SAC on Hopper as ``pinfactory train --algo sac --task hopper`` builds it (one
    environment, MuJoCo rendering 84x84 on EGL, replay buffer, an update per step after
    ``learning_starts``), on one torch thread."""
    import stable_baselines3.sac.sac as sac_module
    import torch

    from trainer.library.training import TrainConfig, build_model, final_returns

    cfg = TrainConfig(algo="sac", task="hopper", encoder="miniconv-4", steps=steps, seed=seed,
                      out=tempfile.mkdtemp(prefix="loop-profile-sac-"), tensorboard=False,
                      progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with contextlib.ExitStack() as stack:
        stack.callback(torch.set_num_threads, threads)
        if profile is not None:
            stack.enter_context(pixel_env_patches(profile))
        model = build_model(cfg)
        if profile is not None:
            p = stack.enter_context(Patches_ctx())
            vec = model.env
            p.wrap(profile, "vec-env copies", vec, "transpose_observations")
            p.wrap(profile, "vec-env copies", vec.venv, "_save_obs")
            p.wrap(profile, "vec-env copies", vec.venv, "_obs_from_buf")
            for env in vec.venv.envs:
                instrument_env(profile, p, env)
            p.wrap(profile, "buffer", model.replay_buffer, "add")
            p.wrap(profile, "buffer", model.replay_buffer, "sample")
            p.wrap(profile, "forward (acting)", model.policy, "predict")
            p.wrap(profile, "forward (update)", model.actor, "action_log_prob")
            p.wrap(profile, "forward (update)", model.critic, "forward")
            p.wrap(profile, "forward (update)", model.critic_target, "forward")
            p.wrap(profile, "optimiser", sac_module, "polyak_update")
            stack.enter_context(torch_patches(profile))
        t0 = time.perf_counter()
        if profile is not None:
            profile.wrap("other", model.learn)(total_timesteps=steps)
        else:
            model.learn(total_timesteps=steps)
        wall = time.perf_counter() - t0
        returns = final_returns(model, 20)
        model.env.close()
    return {"wall_s": wall, "steps": int(model.num_timesteps),
            "steps_per_second": model.num_timesteps / wall,
            "return_last20": float(np.mean(returns)) if returns else None}


class TimedGather(np.ndarray):
    """The dataset's observation array: a fancy-index read (the minibatch gather) is timed as
    "buffer"; what it returns is a plain ndarray."""

    profile: Profile | None = None

    def __getitem__(self, index: Any) -> Any:
        base = self.view(np.ndarray)
        if self.profile is None or not isinstance(index, np.ndarray):
            return base[index]
        return self.profile.wrap("buffer", base.__getitem__)(index)

    def __array_finalize__(self, obj: Any) -> None:
        self.profile = getattr(obj, "profile", None)


def vector_env_rates(steps: int, n_envs: int, seed: int) -> dict[str, float]:
    """Gymnasium's SyncVectorEnv and AsyncVectorEnv (subprocesses) on `n_envs` pixel CartPoles,
    random actions: vector steps x n_envs per second, start-up excluded."""
    import gymnasium as gym

    from trainer.library.pixel_envs import make_pixel_env

    out = {}
    for name, cls in (("sync", gym.vector.SyncVectorEnv), ("async", gym.vector.AsyncVectorEnv)):
        env = cls([lambda: make_pixel_env("cartpole") for _ in range(n_envs)])
        env.reset(seed=seed)
        env.action_space.seed(seed)
        actions = [env.action_space.sample() for _ in range(steps)]
        env.step(actions[0])
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        out[name] = steps * n_envs / (time.perf_counter() - t0)
        env.close()
    return out


def breakdown(profile: Profile, steps: int, wall: float) -> dict[str, Any]:
    per_step = {k: profile.seconds.get(k, 0.0) / steps * 1e3 for k in CATEGORIES}
    total = sum(per_step.values())
    return {"ms_per_step": per_step, "profiled_wall_s": wall, "profiled_ms_per_step": total,
            "calls": dict(profile.calls)}


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def main() -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1024, help="PPO environment steps per run")
    p.add_argument("--dagger-steps", type=int, default=2000,
                   help="labelled frames of a DAgger run")
    p.add_argument("--dagger-rounds", type=int, default=2)
    p.add_argument("--vec-steps", type=int, default=300, help="vector steps per vector env run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hopper-steps", type=int, default=200,
                   help="steps of a pixel SAC run on Hopper (MuJoCo on EGL); 0: none")
    p.add_argument("--hopper-repeats", type=int, default=2)
    p.add_argument("--no-anchors", action="store_true")
    p.add_argument("--wall", type=float, default=540.0,
                   help="start no further round (after the first) past this many seconds")
    args = p.parse_args()
    started = time.perf_counter()
    loads = [load_average()]
    result: dict[str, Any] = {
        "settings": vars(args), "torch": torch.__version__,
        "capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads_ppo": torch.get_num_threads(), "torch_threads_dagger": 1,
        "runs": defaultdict(list), "profiles": defaultdict(list)}
    threads = torch.get_num_threads()
    ppo_run(512, args.seed)  # warm-up (first use of torch, the encoder's tuning cache): not kept
    dagger_run(400, 1, args.seed)
    done = 0
    for r in range(args.repeats):
        if r and time.perf_counter() - started > args.wall * r / (r + 1):
            print(f"stopping after {r} rounds: past the --wall budget", flush=True)
            break
        done += 1
        print(f"round {r + 1}/{args.repeats} (load {load_average()})", flush=True)
        torch.set_num_threads(threads)
        kinds = ["miniconv-4"] + ([] if args.no_anchors
                                  else ["sb3-cnn", "sb3-cnn, 1 thread", "subproc, 1 thread",
                                        "miniconv-4, 1 thread"])
        for kind in kinds if r % 2 == 0 else reversed(kinds):
            result["runs"][f"ppo {kind}"].append(ppo_run(args.steps, args.seed, kind))
            print(f"  ppo {kind}: {result['runs'][f'ppo {kind}'][-1]}", flush=True)
        for kind, loop in (("miniconv-4", f"ppo ({threads} threads)"),
                           ("miniconv-4, 1 thread", "ppo (1 thread)")):
            prof = Profile()
            run = ppo_run(args.steps, args.seed, kind, prof)
            result["profiles"][loop].append(breakdown(prof, run["steps"], run["wall_s"]))
            result["runs"][f"ppo {kind} (profiled)"].append(run)
        result["runs"]["dagger"].append(dagger_run(args.dagger_steps, args.dagger_rounds,
                                                   args.seed))
        prof = Profile()
        run = dagger_run(args.dagger_steps, args.dagger_rounds, args.seed, prof)
        result["profiles"]["dagger (1 thread)"].append(
            breakdown(prof, args.dagger_steps, run["wall_s"]))
        result["runs"]["dagger (profiled)"].append(run)
        torch.set_num_threads(threads)
        if not args.no_anchors:
            result["runs"]["vector env"].append(vector_env_rates(args.vec_steps, 4, args.seed))
        loads.append(load_average())
    if args.hopper_steps:
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
        for r in range(args.hopper_repeats):
            print(f"hopper SAC {r + 1}/{args.hopper_repeats} (load {load_average()})", flush=True)
            result["runs"]["sac hopper, 1 thread"].append(sac_run(args.hopper_steps, args.seed))
            prof = Profile()
            run = sac_run(args.hopper_steps, args.seed, prof)
            result["profiles"]["sac hopper (1 thread)"].append(
                breakdown(prof, run["steps"], run["wall_s"]))
            result["runs"]["sac hopper, 1 thread (profiled)"].append(run)
        loads.append(load_average())
    result["load_average"] = loads
    result["repeats_done"] = done
    result["bench_wall_s"] = time.perf_counter() - started
    summarise(result)
    path = write_result("loop_profile", {**result, "runs": dict(result["runs"]),
                                         "profiles": dict(result["profiles"])})
    plot(result)
    print(f"wrote {path} and {RESULTS / 'loop_profile.png'} in {result['bench_wall_s']:.0f} s")


def _median(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return statistics.median(kept) if kept else None


def summarise(result: dict[str, Any]) -> None:
    """Medians into result["summary"], and the tables printed."""
    summary: dict[str, Any] = {"breakdown_ms_per_step": {}, "steps_per_second": {},
                               "returns": {}}
    for loop, profiles in result["profiles"].items():
        med = {k: statistics.median(pr["ms_per_step"][k] for pr in profiles)
               for k in CATEGORIES}
        total = sum(med.values())
        summary["breakdown_ms_per_step"][loop] = med
        summary[f"{loop}_unavoidable_fraction"] = sum(med[k] for k in UNAVOIDABLE) / total
        summary[f"{loop}_compute_fraction_with_acting"] = (
            sum(med[k] for k in (*UNAVOIDABLE, "forward (acting)")) / total)
    for name, runs in result["runs"].items():
        if name == "vector env":
            for k in ("sync", "async"):
                summary["steps_per_second"][f"gymnasium {k} vector env (4 envs)"] = \
                    statistics.median(r[k] for r in runs)
            continue
        summary["steps_per_second"][name] = statistics.median(r["steps_per_second"]
                                                              for r in runs)
        key = "return_last20" if "return_last20" in runs[0] else "student_return"
        summary["returns"][name] = [r[key] for r in runs]
    result["summary"] = summary
    loops = list(summary["breakdown_ms_per_step"])
    rows = []
    for k in CATEGORIES:
        row: list[object] = [k]
        for loop in loops:
            ms = summary["breakdown_ms_per_step"][loop][k]
            total = sum(summary["breakdown_ms_per_step"][loop].values())
            row.append(f"{ms:.3f} ({100 * ms / total:.1f}%)")
        rows.append(row)
    rows.append(["total", *[f"{sum(summary['breakdown_ms_per_step'][lp].values()):.3f}"
                            for lp in loops]])
    rows.append(["update compute + physics",
                 *[f"{100 * summary[f'{lp}_unavoidable_fraction']:.1f}%" for lp in loops]])
    print(table(["ms per env step (median)", *loops], rows))
    print(table(["run", "steps/s (median)", "returns"],
                [[k, f"{v:.1f}", ", ".join("-" if x is None else f"{x:.1f}"
                                            for x in summary["returns"].get(k, []))]
                 for k, v in summary["steps_per_second"].items()]))
    print("machine:", machine()["cpu"], result["capability"], "load", result["load_average"])


def plot(result: dict[str, Any]) -> None:
    """Each loop's breakdown as shares of its wall time (the loops differ 50-fold in ms)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = result["summary"]["breakdown_ms_per_step"]
    loops = list(data)
    totals = np.array([sum(data[lp].values()) for lp in loops])
    labels = [f"{lp}\n{t:.2f} ms/step" for lp, t in zip(loops, totals, strict=True)]
    fig, ax = plt.subplots(figsize=(8, 4.8))
    bottom = np.zeros(len(loops))
    colours = plt.get_cmap("tab20").colors
    for i, k in enumerate(CATEGORIES):
        values = 100 * np.array([data[lp][k] for lp in loops]) / totals
        ax.bar(labels, values, bottom=bottom, label=k, color=colours[i % len(colours)],
               hatch="//" if k in UNAVOIDABLE else None)
        bottom += values
    ax.set_ylabel("% of wall time (medians)")
    ax.set_title("Where a pixel training step goes (hatched: update compute + physics)")
    ax.tick_params(axis="x", labelsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(RESULTS / "loop_profile.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
