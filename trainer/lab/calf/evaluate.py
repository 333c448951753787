"""Evaluation of trained CALF policies across deployment modes, and the statistics reported.

Modes (thesis section 8.4.5, with emulated links standing in for the real ones):

- ``sim-clean``: virtual clock, no network (Mode 1);
- ``sim-net``: virtual clock with the Wi-Fi-normal model (Mode 2); ``sim-degraded`` the same
  with Wi-Fi-degraded;
- ``rt-ethernet``, ``rt-wifi-normal``, ``rt-wifi-degraded``: real time, environment and policy
  in separate processes over the bridge (UDP), through a ``WallClockShim`` with the link's
  model on loopback (Mode 3, emulated).

Episode ``i`` of every mode starts from environment seed ``CALF_EVAL_SEED + i``, so the modes see
the same initial states.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainer.lab.calf.calf_envs import EnvSpec, env_spec, make_env
from trainer.lab.calf.calf_training import load_run_config
from trainer.lab.calf.modes import MODES, RT_MODES, SIM_MODES
from trainer.lab.calf.policy import PolicyRunner
from trainer.library.net.models import EdgeModel
from trainer.library.net.presets import preset, regime
from trainer.library.net.tracer import LatencyTracer

CALF_EVAL_SEED = 100_000


def mode_edge(mode: str) -> EdgeModel:
    """The network model of a deployment mode."""
    if mode == "sim-clean":
        return regime("baseline")
    if mode in SIM_MODES:
        return preset(SIM_MODES[mode])
    if mode in RT_MODES:
        return preset(RT_MODES[mode])
    raise ValueError(f"mode={mode!r} is not one of {', '.join(MODES)}")


@dataclass
class ModeResult:
    """Per-episode outcomes of one policy in one mode."""

    returns: list[float] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, float | None]:
        """Mean return and success; latency percentiles (None if no decision was timed)."""
        lat = np.asarray(self.latencies_ms)

        def pct(q: float) -> float | None:
            return float(np.percentile(lat, q)) if lat.size else None

        return {"return": float(np.mean(self.returns)), "success": float(np.mean(self.successes)),
                "episodes": len(self.returns), "latency_p50_ms": pct(50),
                "latency_p95_ms": pct(95), "decisions_timed": int(lat.size)}


def evaluate_sim(runner: PolicyRunner, spec: EnvSpec, edge: EdgeModel, episodes: int,
                 max_steps: int | None = None,
                 delivery: dict[str, Any] | None = None) -> ModeResult:
    """Episodes in virtual time; latency is observation age at decision plus action age.

    ``delivery``: the training config's action delivery (``TrainConfig.delivery()``).
    """
    env = make_env(spec, edge, **(delivery or {}))
    out = ModeResult()
    for ep in range(episodes):
        obs, info = env.reset(seed=CALF_EVAL_SEED + ep)
        runner.reset(seed=CALF_EVAL_SEED + ep)
        ages = [info["calf"]["obs_age_ms"]]  # per step k: age of the observation acted on
        total, reward, k, done = 0.0, 0.0, 0, False
        last_sent = None
        while not done and (max_steps is None or k < max_steps):
            obs, reward, terminated, truncated, info = env.step(runner.act(obs))
            k += 1
            total += float(reward)
            done = terminated or truncated
            calf = info["calf"]
            if calf["act_age_ms"] is not None:
                sent_step = round((k - 1) - calf["act_age_ms"] / spec.period_ms)
                # decisions on the reset observation (age = time since reset) are not timed
                on_reset_obs = abs(ages[sent_step] - sent_step * spec.period_ms) < 1e-6
                if sent_step != last_sent and not on_reset_obs:
                    last_sent = sent_step
                    out.latencies_ms.append(calf["act_age_ms"] + ages[sent_step])
            ages.append(calf["obs_age_ms"])
        out.returns.append(total)
        out.successes.append(spec.succeeded(total, float(reward)))
    env.close()
    return out


LINKS = ("auto", "netns", "loopback")


class PolicyProcess:
    """A policy server in a child process (``pinfactory serve RUN --handler calf``).

    ``prefix`` runs it through a wrapper (e.g. ``ip netns exec NS``); ``host`` is the address
    it listens on.
    """

    def __init__(self, run_dir: Path, transport: str = "udp", prefix: list[str] | None = None,
                 host: str = "127.0.0.1", actions: str = "", trust_pickle: bool = False) -> None:
        from trainer.library.serve.launcher import ServerProcess, serve_command

        argv = serve_command("calf", run_dir, "--transport", transport, "--host", host,
                             "--port", "0", *(["--actions", actions] if actions else []),
                             *(["--trust-pickle"] if trust_pickle else []))
        self._proc = ServerProcess([*(prefix or []), *argv],
                                   name=f"policy server for {run_dir}").start()
        self.address = self._proc.address

    def close(self) -> None:
        self._proc.close()

    def __enter__(self) -> PolicyProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def evaluate_rt(server: tuple[str, int], spec: EnvSpec, edge: EdgeModel, episodes: int,
                seed: int, max_steps: int | None = None, transport: str = "udp",
                trace_dir: Path | None = None,
                delivery: dict[str, Any] | None = None) -> ModeResult:
    """Real-time episodes against a running policy server, through a wall-clock shim."""
    from trainer.lab.calf.realtime import run_episodes

    tracer = LatencyTracer()
    results = asyncio.run(run_episodes(spec, server, edge, episodes=episodes, seed=seed,
                                       transport=transport, max_steps=max_steps,  # type: ignore[arg-type]
                                       tracer=tracer, **(delivery or {})))
    if trace_dir is not None:
        tracer.write(trace_dir)
    out = ModeResult()
    for r in results:
        out.returns.append(r.episode_return)
        out.successes.append(r.success)
        out.latencies_ms.extend(r.latencies_ms)
    return out


def evaluate_rt_process(run_dir: Path, server: tuple[str, int], mode: str, episodes: int,
                        seed: int, max_steps: int | None, transport: str,
                        trace_dir: Path | None, prefix: list[str]) -> ModeResult:
    """``evaluate_rt`` in a child process (``trainer.lab.calf.rt_client``) run through
    ``prefix``."""
    argv = [*prefix, sys.executable, "-m", "trainer.lab.calf.rt_client", str(run_dir), server[0],
            str(server[1]), "--mode", mode, "--episodes", str(episodes), "--seed", str(seed),
            "--transport", transport]
    if max_steps is not None:
        argv += ["--max-steps", str(max_steps)]
    if trace_dir is not None:
        argv += ["--trace-dir", str(trace_dir)]
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"real-time episodes for {run_dir} ({mode}) failed: "
                           f"{proc.stderr.strip().splitlines()[-1:]}")
    raw = json.loads(proc.stdout.strip().splitlines()[-1])
    return ModeResult(raw["returns"], raw["successes"], raw["latencies_ms"])


_NETNS_PREFIX = "pfcalf"


def _remove_orphaned_links() -> None:
    """Delete the namespaces of evaluations whose process has gone (killed runs)."""
    from trainer.library.net.netns import list_namespaces, remove_stale

    for ns in list_namespaces():
        match = re.fullmatch(rf"{_NETNS_PREFIX}(\d+)-(srv|dev)", ns)
        if match is None:
            continue
        try:
            os.kill(int(match[1]), 0)
        except ProcessLookupError:
            remove_stale(f"{_NETNS_PREFIX}{match[1]}")
        except PermissionError:
            pass  # alive, someone else's


def _open_link(link: str, log) -> Any:
    """A ``NetnsLink`` for ``link`` "netns" (or "auto" where namespaces work), else None.

    Each evaluating process gets its own pair of namespaces (named after its pid), so
    evaluations can run side by side.
    """
    if link not in LINKS:
        raise ValueError(f"link={link!r} is not one of {', '.join(LINKS)}")
    if link == "loopback":
        return None
    from trainer.library.net.netns import NetnsLink, NetnsUnavailable

    ns = NetnsLink(prefix=f"{_NETNS_PREFIX}{os.getpid()}")
    try:
        _remove_orphaned_links()
        ns.create()
    except (NetnsUnavailable, FileNotFoundError) as exc:
        if link == "netns":
            raise
        log(f"  network namespaces unavailable ({exc}); real-time modes run on loopback")
        return None
    return ns


def evaluate_run(run_dir: Path, modes: tuple[str, ...], episodes: int, rt_episodes: int,
                 rt_max_steps: int | None = None, transport: str = "udp",
                 log=print, link: str = "auto", actions: str = "",
                 trust_pickle: bool = False) -> dict[str, dict[str, float]]:
    """Every requested mode for one trained policy; also saved in ``run_dir/eval.json``, beside
    the other modes an earlier evaluation of the same training, with the same ``actions``
    ("greedy" or "sampled"; "": the environment's), recorded there.

    Real-time modes run the policy server and the environment as two processes: with
    ``link`` "netns" (or "auto", where the machine allows) in two network namespaces joined
    by a veth pair, the environment's wall-clock shim impairing the traffic between them;
    with "loopback" (or "auto" elsewhere) the environment runs in this process, on loopback.
    A run with SB3's ``model.zip`` alone (a pickle) is loaded only with ``trust_pickle``.
    """
    cfg = load_run_config(run_dir)
    spec = env_spec(cfg.env)
    runner = PolicyRunner(run_dir / "model.zip", spec, actions, trust_pickle)
    summary: dict[str, dict[str, float]] = {}
    for mode in (m for m in modes if m in SIM_MODES):
        summary[mode] = evaluate_sim(runner, spec, mode_edge(mode), episodes,
                                     delivery=cfg.delivery()).summary()
        log(f"  {run_dir.name} {mode}: {format_mode_summary(summary[mode])}")
    rt = [m for m in modes if m in RT_MODES]
    if rt:
        summary |= evaluate_rt_modes(run_dir, cfg, spec, rt, rt_episodes, rt_max_steps,
                                     transport, link, log, runner.actions, trust_pickle)
    path = run_dir / "eval.json"
    earlier = json.loads(path.read_text()) if path.exists() else {}
    same = (earlier.get("config") == asdict(cfg)
            and recorded_actions(earlier) == runner.actions)
    record = {"config": asdict(cfg), "actions": runner.actions,
              "modes": (earlier.get("modes", {}) if same else {}) | summary}
    path.write_text(json.dumps(record, indent=2) + "\n")
    return summary


def format_mode_summary(summary: dict[str, Any]) -> str:
    """One mode's summary as a line a person reads: success, return, latency, episodes."""
    parts = [f"success {100 * summary['success']:.0f}%", f"return {summary['return']:.1f}",
             f"{summary['episodes']} episodes"]
    p50, p95 = summary.get("latency_p50_ms"), summary.get("latency_p95_ms")
    if p50 is not None and p95 is not None:
        parts.append(f"latency p50 {p50:.1f} ms / p95 {p95:.1f} ms")
    if "link" in summary:
        parts.append(f"link {summary['link']}")
    return ", ".join(parts)


def recorded_actions(record: dict[str, Any]) -> str:
    """How the actions of an ``eval.json`` record were picked (greedy before the choice)."""
    return record.get("actions", "greedy")


def evaluate_rt_modes(run_dir: Path, cfg: Any, spec: EnvSpec, rt: list[str], episodes: int,
                      max_steps: int | None, transport: str, link: str,
                      log, actions: str = "",
                      trust_pickle: bool = False) -> dict[str, dict[str, Any]]:
    """Real-time modes of one run (``evaluate_run``'s): one policy process, one link each."""
    summary: dict[str, dict[str, Any]] = {}
    ns = _open_link(link, log)
    try:
        server = ({"prefix": ns.exec_in("server", []), "host": ns.address("server")}
                  if ns is not None else {})
        with PolicyProcess(run_dir, transport, actions=actions, trust_pickle=trust_pickle,
                           **server) as proc:
            for mode in rt:
                trace_dir = run_dir / "traces" / mode
                if ns is not None:
                    res = evaluate_rt_process(run_dir, proc.address, mode, episodes, CALF_EVAL_SEED,
                                              max_steps, transport, trace_dir,
                                              ns.exec_in("device", []))
                else:
                    res = evaluate_rt(proc.address, spec, mode_edge(mode), episodes, CALF_EVAL_SEED,
                                      max_steps, transport, trace_dir, cfg.delivery())
                summary[mode] = res.summary() | {"link": "netns" if ns else "loopback"}
                log(f"  {run_dir.name} {mode}: {format_mode_summary(summary[mode])}")
    finally:
        if ns is not None:
            ns.close()
    return summary


def find_runs(root: Path) -> list[Path]:
    """Every directory under ``root`` (itself included) holding a trained policy.

    A run's intermediate saves (``checkpoints/`` below ``root``) are left out: evaluate one by
    naming it.
    """
    return sorted(p.parent for p in root.rglob("config.json")
                  if any((p.parent / f).exists() for f in ("model.json", "model.zip"))
                  and "checkpoints" not in p.parent.relative_to(root).parts)


def gap_stats(clean: list[float], mode: list[float]) -> dict[str, float]:
    """Sim-to-real gap per seed, (clean - mode) / clean, its mean, and the paired t-test."""
    c, m = np.asarray(clean, float), np.asarray(mode, float)
    safe = np.where(c == 0, 1.0, c)
    gaps = np.where(c == 0, 0.0, (c - m) / safe)
    return {"gap_mean": float(np.mean(gaps)), "gap_std": float(np.std(gaps))} | \
        compare_regimes(clean, mode)


def compare_regimes(a: list[float], b: list[float]) -> dict[str, float]:
    """Paired t-test of two regimes' per-seed numbers (same seeds): ``{"t", "p"}``, or ``{}``
    with fewer than two seeds or when every seed differs by the same amount (t undefined)."""
    from scipy.stats import ttest_rel

    diff = np.subtract(a, b, dtype=float)
    # up to rounding: success rates such as 0.84 - 0.24 and 0.76 - 0.16 differ in the last bit
    scale = max(1.0, float(np.abs(np.concatenate([a, b], dtype=float)).max()))
    if len(diff) < 2 or np.ptp(diff) <= 1e-9 * scale:
        return {}
    t = ttest_rel(a, b)
    return {"t": float(t.statistic), "p": float(t.pvalue)}
