"""The validation pipeline (thesis §6.3.2-§6.4.2): six stages, each a gate with stated
thresholds, run on each candidate inside a `trainer.lab.craft.sandbox.Sandbox` worker.

Stages, in order (`STAGES`); a candidate stops at the first it fails, and its
`CandidateVerdict` names
that stage and the reason (``"<kind>: <detail>"``):

``load``
    ``candidate.json`` reads (`trainer.lab.craft.candidates.read_candidate`); a family
    candidate's family exists and builds an environment from its parameters; a code
    candidate's ``env.py`` imports and its ``make_env()`` returns an environment.
``api``
    the environment is a ``gymnasium.Env`` with exactly ``Box(0, 255, (84, 84, 3), uint8)``
    observations and ``MultiDiscrete([5, 2, 2])`` actions and render mode ``"rgb_array"``;
    ``reset(seed=...)`` returns ``(obs, info)``, ``step`` the 5-tuple ``(obs, reward,
    terminated, truncated, info)`` with a real reward and bool flags, for `API_STEPS` random
    steps; every observation is an 84x84x3 uint8 array and ``render()`` returns that same
    frame.
``invariants``
    `INVARIANT_EPISODES` random-policy episodes: every reward finite and within
    ``±MAX_ABS_REWARD``; each episode ends (terminated or truncated) within ``MAX_STEPS``;
    the observations change (at least `MIN_DISTINCT_FRAMES` distinct frames over the
    episodes) and carry information (not every frame one flat colour).
``determinism``
    the first random episode, replayed with the same seed and actions on the same
    environment and on a fresh ``make_env()``, gives the same observation bytes, rewards and
    ends at every step.
``random_agent``
    InstaDeath: a no-op policy's episodes end (terminated) within `INSTADEATH_STEPS` steps
    in at least `INSTA_FRACTION` of `NOOP_EPISODES`. InstaWin: random play (`RANDOM_EPISODES`
    episodes) reaches a high return in at least `INSTA_FRACTION` of them, where high is
    (a) within `INSTAWIN_RATIO` of the privileged agent's mean return (a positive one), or
    (b) the environment's declared ``spec.reward_threshold``, or (c) an ``info`` success flag
    (``is_success``, ``success``, ``won``) at the episode's end.
``privileged``
    the privileged agent (a family's, or the ``PrivilegedPolicy`` of a code candidate's
    ``env.py``; none is a rejection) over `PRIVILEGED_EPISODES` episodes. Too hard: its mean
    return does not beat random play's by `too_hard_margin`. Too easy: it hits the maximum
    with near certainty: every episode runs to the step cap without failing and collects
    `TOO_EASY_SHARE` of the best one-step reward seen on every step, or every episode reaches
    the declared ``spec.reward_threshold``. It must not change the state
    it reads (``render()`` after each ``act`` must still be the observation it acted on).

Any exception, hang, crash, memory or CPU exhaustion, or refused access (network, files
outside the folder, processes: see `trainer.lab.craft.sandbox`) is a rejection at the stage it
happened in, never an exception of `validate_candidate`'s. Episode ``i`` of every policy is
played with
``reset(seed=candidate.seed + i)``; random actions come from a generator seeded with
``(candidate.seed, i)``, so a candidate's verdict is the same wherever it is computed.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trainer.lab.craft.candidates import ENV_FILE, read_candidate
from trainer.lab.craft.interface import ACTION_NVEC, MAX_STEPS, OBSERVATION_SHAPE
from trainer.lab.craft.sandbox import Limits, Outcome, Sandbox

STAGES = ("load", "api", "invariants", "determinism", "random_agent", "privileged")
#: the code-level tests, what the code generator's repair loop runs
CODE_STAGES = ("load", "api", "invariants", "determinism")
VALIDATION_FILE = "validation.json"
VALIDATION_FORMAT = "pinfactory-craft-validation"
VALIDATION_VERSION = 1
#: the worker's entry and the modules its server imports once
ENTRY = "trainer.lab.craft.validation:check_in_sandbox"
WARM = ("numpy", "gymnasium", "trainer.lab.craft.validation", "trainer.lab.craft.families")

# ---- thresholds, each with its reason ------------------------------------------------
#: api: random steps whose returns are type-checked (and rendered) before the long episodes;
#: enough to pass one episode end in an environment that ends at once
API_STEPS = 8
#: invariants: random episodes; the first is the one determinism replays
INVARIANT_EPISODES = 2
#: invariants: the largest |reward| of one step. Game scores per step fit well inside it;
#: beyond it, Q-learning targets (the study's DQN, gamma 0.99) lose float32 precision
MAX_ABS_REWARD = 1000.0
#: invariants: fewer distinct frames than this over the episodes is a picture that does not
#: change (a static screen and one that flips between two frames carry no state)
MIN_DISTINCT_FRAMES = 3
#: random_agent: random-play episodes (the invariants' two and three more): the baseline the
#: privileged agent must beat and the sample InstaWin is judged on
RANDOM_EPISODES = 5
#: random_agent: no-op episodes for InstaDeath
NOOP_EPISODES = 3
#: random_agent: a no-op episode terminated within this many steps died at once: about a
#: second at the 15 fps the families render, too soon for any policy to have acted
INSTADEATH_STEPS = 10
#: random_agent: "consistently": the share of episodes that must show InstaWin/InstaDeath
INSTA_FRACTION = 0.8
#: random_agent: random play within this share of the privileged agent's mean return is as
#: good as state-informed play: nothing to learn
INSTAWIN_RATIO = 0.9
#: privileged: episodes of the privileged agent (seeds differ, so two already show whether
#: its outcome varies). The agent is most of a candidate's cost (over 90% of a Tetris
#: variant's CPU: a placement search per piece, episodes of up to MAX_STEPS), and two keep
#: 1,000 variants within 15 minutes on two shared cores
PRIVILEGED_EPISODES = 2
#: privileged: the privileged agent must beat random play's mean return by this share of
#: its magnitude ...
TOO_HARD_REL_MARGIN = 0.1
#: ... and by this many standard errors of random play's mean (so noise is not a win) ...
TOO_HARD_SEMS = 2.0
#: ... and by at least this much (random and privileged both at exactly 0 is too hard)
TOO_HARD_MIN_MARGIN = 1e-6
#: privileged: the share of the ceiling (the best one-step reward seen, on every step of an
#: episode that never fails) that counts as hitting the maximum
TOO_EASY_SHARE = 0.95
#: the info keys read as "this episode was won" (SB3's, and common spellings)
SUCCESS_KEYS = ("is_success", "success", "won")


@dataclass(frozen=True)
class CandidateVerdict:
    """One candidate's outcome: ``stage`` is the stage that rejected it, or ``"accepted"``;
    ``reason`` says why (``"<kind>: <detail>"``; empty when accepted); ``stats`` holds what
    each stage measured (returns, lengths, distinct frames, ...)."""

    id: str
    accepted: bool
    stage: str
    reason: str
    stats: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The verdict as ``validation.json`` stores it."""
        return asdict(self)

    @property
    def kind(self) -> str:
        """The reason's kind (``"InstaWin"``, ``"timeout"``, ...): its text before ``:``."""
        return self.reason.partition(":")[0] if self.reason else ""


def too_hard_margin(random_returns: Sequence[float]) -> float:
    """How much the privileged agent's mean return must exceed random play's mean."""
    n = len(random_returns)
    mean = sum(random_returns) / n
    sem = math.sqrt(sum((r - mean) ** 2 for r in random_returns) / (n - 1) / n) if n > 1 else 0.0
    return max(TOO_HARD_REL_MARGIN * abs(mean), TOO_HARD_SEMS * sem, TOO_HARD_MIN_MARGIN)


# ---------------------------------------------------------------- the parent's side


def check_stages(stages: Sequence[str] | None) -> tuple[str, ...]:
    """``stages`` (default: all) in pipeline order; ValueError naming an unknown one."""
    if stages is None:
        return STAGES
    for s in stages:
        if s not in STAGES:
            raise ValueError(f"stage {s!r} is unknown; the stages are {', '.join(STAGES)}")
    if not stages:
        raise ValueError("stages is empty; give at least one of " + ", ".join(STAGES))
    return tuple(s for s in STAGES if s in stages)


def validate_candidate(folder: Path, limits: Limits | None = None,
                       stages: Sequence[str] | None = None,
                       *, sandbox: Sandbox | None = None) -> CandidateVerdict:
    """Run ``stages`` (default: all of `STAGES`) on the candidate in ``folder`` in a sandbox
    worker; the `CandidateVerdict` names the stage that rejected it. ``sandbox`` reuses a running
    server (default: one per process, started on first use)."""
    box = sandbox if sandbox is not None else shared_sandbox()
    return validate_costed(Path(folder), limits, check_stages(stages), box)[0]


def validate_costed(folder: Path, limits: Limits | None, stages: Sequence[str],
                    box: Sandbox) -> tuple[CandidateVerdict, float]:
    """`validate_candidate` on a given server, with the CPU seconds its worker used."""
    folder = Path(folder)
    try:
        cand = read_candidate(folder)
    except (OSError, ValueError) as exc:
        return CandidateVerdict(folder.name, False, "load", f"candidate: {exc}", {}), 0.0
    outcome = box.run(folder, ENTRY, check_stages(stages), limits)
    return verdict_from(cand.id, outcome), outcome.cpu_s


def verdict_from(cid: str, outcome: Outcome) -> CandidateVerdict:
    """The `CandidateVerdict` for a worker's `Outcome` (a failure is a rejection at its stage)."""
    f = outcome.failure
    if f is None:
        r = outcome.result
        return CandidateVerdict(cid, bool(r["accepted"]), str(r["stage"]), str(r["reason"]),
                       dict(r["stats"]))
    stage = f.stage or "load"
    kind = {"timeout": "timeout", "cpu": "cpu", "signal": "crashed", "exit": "exited",
            "protocol": "protocol"}[f.kind]
    if f.kind == "signal" and f.detail.startswith("crashed: "):
        detail = f.detail[len("crashed: "):]
    else:
        detail = f.detail
    return CandidateVerdict(cid, False, stage, f"{kind}: {detail}", {})


_shared: Sandbox | None = None
_shared_lock = threading.Lock()


def shared_sandbox() -> Sandbox:
    """This process's sandbox server for `validate_candidate` (started once, ended at exit)."""
    global _shared
    with _shared_lock:
        if _shared is None:
            import atexit

            _shared = Sandbox(WARM)
            atexit.register(_shared.close)
        return _shared


# ---------------------------------------------------------------- validation.json


def stage_counts(verdicts: Sequence[CandidateVerdict], stages: Sequence[str] = STAGES
                 ) -> list[dict[str, Any]]:
    """Per stage: how many candidates entered it (``input``) and passed it (``output``)."""
    order = {s: i for i, s in enumerate(stages)}
    rows = []
    for i, s in enumerate(stages):
        entered = sum(1 for v in verdicts if v.accepted or order.get(v.stage, -1) >= i)
        passed = sum(1 for v in verdicts if v.accepted or order.get(v.stage, -1) > i)
        rows.append({"stage": s, "input": entered, "output": passed})
    return rows


def format_stage_table(verdicts: Sequence[CandidateVerdict], stages: Sequence[str] = STAGES) -> str:
    """The pipeline's counts as the thesis's Table 6.1 (stage, input, output, pass rate,
    overall) and the rejections by stage and kind."""
    rows = stage_counts(verdicts, stages)
    lines = [f"{'stage':<14}{'input':>8}{'output':>8}{'pass rate':>11}"]
    for r in rows:
        lines.append(f"{r['stage']:<14}{r['input']:>8}{r['output']:>8}"
                     f"{_rate(r['output'], r['input']):>11}")
    total, kept = len(verdicts), sum(v.accepted for v in verdicts)
    lines.append(f"{'overall':<14}{total:>8}{kept:>8}{_rate(kept, total):>11}")
    reasons: dict[tuple[str, str], int] = {}
    for v in verdicts:
        if not v.accepted:
            reasons[(v.stage, v.kind)] = reasons.get((v.stage, v.kind), 0) + 1
    if reasons:
        lines.append("rejections: " + ", ".join(
            f"{stage}/{kind} {n}" for (stage, kind), n in
            sorted(reasons.items(), key=lambda kv: (stages.index(kv[0][0])
                                                    if kv[0][0] in stages else 99, -kv[1]))))
    return "\n".join(lines)


def _rate(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f}%" if b else "-"


def write_validation(directory: Path, verdicts: Sequence[CandidateVerdict],
                     stages: Sequence[str] = STAGES, limits: Limits | None = None) -> Path:
    """Write ``directory/validation.json`` (replacing it whole) and return its path."""
    doc = {
        "format": VALIDATION_FORMAT, "version": VALIDATION_VERSION,
        "stages_run": list(stages),
        "limits": asdict(limits or Limits()),
        "stages": stage_counts(verdicts, stages),
        "verdicts": [v.to_json() for v in verdicts],
    }
    path = Path(directory) / VALIDATION_FILE
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


def read_validation(directory: Path) -> list[CandidateVerdict]:
    """The verdicts of ``directory/validation.json``; one ValueError line if it is not one."""
    from trainer.library.run_files import read_format_json

    path = Path(directory) / VALIDATION_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not there; run `pinfactory craft validate "
                                f"{directory}` first")
    doc = read_format_json(path, VALIDATION_FORMAT, VALIDATION_VERSION,
                           "an ENV-CRAFT validation file", max_bytes=1 << 30)
    items = doc.get("verdicts")
    if not isinstance(items, list):
        raise ValueError(f"{path}: verdicts = {type(items).__name__}: expected a list")
    out = []
    for i, v in enumerate(items):
        try:
            out.append(CandidateVerdict(str(v["id"]), bool(v["accepted"]), str(v["stage"]),
                               str(v["reason"]), dict(v.get("stats") or {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: verdicts[{i}] is not a verdict ({exc!r} missing or "
                             "malformed)") from None
    return out


def accepted_ids(directory: Path) -> list[str]:
    """The ids ``directory/validation.json`` accepted, in its order."""
    return [v.id for v in read_validation(directory) if v.accepted]


# ---------------------------------------------------------------- the worker's side


class Rejected(Exception):
    """A candidate failed a check: ``reason`` is ``"<kind>: <detail>"``; ``stage`` overrides
    the running stage where the failure belongs to another (the privileged agent's)."""

    def __init__(self, reason: str, stage: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.stage = stage


@dataclass
class _Episode:
    seed: int
    length: int = 0
    ret: float = 0.0
    terminated: bool = False
    truncated: bool = False
    success: bool = False
    trace: list[tuple[int, float, bool, bool]] = field(default_factory=list)
    first: int = 0
    digests: set[int] = field(default_factory=set)
    frames: int = 0
    max_abs_reward: float = 0.0
    max_reward: float = -math.inf


def check_in_sandbox(folder: Path, stages: Sequence[str],
                     report: Callable[[str], None]) -> dict[str, Any]:
    """The sandbox worker's entry: run ``stages`` on the candidate in ``folder`` (the current
    directory) and return the verdict's ``accepted``, ``stage``, ``reason`` and ``stats``."""
    from trainer.lab.craft.sandbox import refusals

    checks = _Checks(Path(folder), report)
    stage = "load"
    for stage in ("load", *(s for s in stages if s != "load")):
        report(stage)
        try:
            getattr(checks, "stage_" + stage)(stages)
            problem = None
        except Rejected as exc:
            problem = (exc.stage or stage, exc.reason)
        except MemoryError:
            problem = (stage, "memory: ran out of memory (MemoryError at the sandbox's "
                              "address-space limit)")
        except RecursionError:
            problem = (stage, "crashed: RecursionError (unbounded recursion)")
        except BaseException as exc:  # noqa: B036 - SystemExit from a candidate is a rejection
            problem = (stage, f"raised: {_describe(exc)}")
        refused = refusals()
        if refused:
            problem = (problem[0] if problem else stage, f"refused: {refused[0]}")
        if problem is not None:
            return {"accepted": False, "stage": problem[0], "reason": problem[1],
                    "stats": checks.stats}
    return {"accepted": True, "stage": "accepted", "reason": "", "stats": checks.stats}


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:300]}" if text else type(exc).__name__


class _Checks:
    """The stages' checks on one candidate, run in the worker; episodes are cached so that
    later stages reuse what earlier ones played."""

    def __init__(self, folder: Path, report: Callable[[str], None]) -> None:
        self.folder = folder
        self.report = report
        self.stats: dict[str, Any] = {}
        self.make: Callable[[], Any] | None = None
        self.make_policy: Callable[[], Any] | None = None
        self.env: Any = None
        self.seed = 0
        self._random: dict[int, tuple[_Episode, Any]] = {}
        self._privileged: list[_Episode] | None = None
        self.informative = False  #: a frame of more than one colour was seen

    # -- candidate calls ------------------------------------------------------------------

    @staticmethod
    def call(what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)``; an exception in it is a rejection naming ``what``."""
        try:
            return fn(*args, **kwargs)
        except (Rejected, MemoryError, RecursionError):
            raise
        except BaseException as exc:  # noqa: B036
            raise Rejected(f"raised: {what} raised {_describe(exc)}") from None

    # -- load -----------------------------------------------------------------------------

    def stage_load(self, stages: Sequence[str]) -> None:
        cand = read_candidate(self.folder)
        self.seed = cand.seed
        self.stats["load"] = {"source": cand.source}
        if cand.source == "family":
            from trainer.lab.craft.families import FAMILIES

            fam = FAMILIES.get(cand.family)
            if fam is None:
                raise Rejected(f"family: {cand.family!r} is not a family; the families are "
                               f"{', '.join(sorted(FAMILIES))}")
            params = cand.params
            self.stats["load"]["family"] = cand.family
            self.make = lambda: fam.make_env(params)
            self.make_policy = lambda: fam.privileged_policy(params)
        else:
            path = self.folder / ENV_FILE
            if not path.is_file():
                raise Rejected(f"missing: a code candidate needs {ENV_FILE}; its folder has "
                               "none")
            module = self.call(f"importing {ENV_FILE}", _import_file, path)
            make = getattr(module, "make_env", None)
            if not callable(make):
                raise Rejected(f"missing: {ENV_FILE} defines no make_env() function")
            self.make = make
            cls = getattr(module, "PrivilegedPolicy", None)
            self.make_policy = cls if callable(cls) else None
        self.env = self.call("make_env()", self.make)

    # -- api ------------------------------------------------------------------------------

    def stage_api(self, stages: Sequence[str]) -> None:
        import gymnasium as gym
        import numpy as np

        env = self.env
        if not isinstance(env, gym.Env):
            raise Rejected(f"type: make_env() returned a {type(env).__name__}, not a "
                           "gymnasium.Env")
        obs_space, act_space = env.observation_space, env.action_space
        if not (isinstance(obs_space, gym.spaces.Box) and obs_space.shape == OBSERVATION_SHAPE
                and obs_space.dtype == np.uint8 and np.all(obs_space.low == 0)
                and np.all(obs_space.high == 255)):
            raise Rejected(f"spaces: observation_space is {obs_space!r}; the interface's is "
                           f"Box(0, 255, {OBSERVATION_SHAPE}, uint8)")
        if not (isinstance(act_space, gym.spaces.MultiDiscrete)
                and act_space.nvec.tolist() == list(ACTION_NVEC)
                and not np.any(getattr(act_space, "start", 0))):
            raise Rejected(f"spaces: action_space is {act_space!r}; the interface's is "
                           f"MultiDiscrete({list(ACTION_NVEC)})")
        if getattr(env, "render_mode", None) != "rgb_array":
            raise Rejected(f"render: render_mode is {getattr(env, 'render_mode', None)!r}; the "
                           "interface renders 'rgb_array' frames")
        actions = _random_actions(self.seed, 0, API_STEPS)
        self._reset(env, self.seed, check_render=True)
        for t in range(API_STEPS):
            _, _, terminated, truncated, _ = self._step(env, actions[t], t + 1,
                                                          check_render=True)
            if terminated or truncated:
                self._reset(env, self.seed + 1, check_render=True)
        self.stats["api"] = {"steps": API_STEPS}

    def _reset(self, env: Any, seed: int, check_render: bool = False) -> Any:
        out = self.call(f"reset(seed={seed})", env.reset, seed=seed)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise Rejected(f"reset: reset() returned {_kind(out)}, not the tuple (obs, info)")
        obs, info = out
        _check_obs(obs, f"reset(seed={seed})")
        if not isinstance(info, dict):
            raise Rejected(f"reset: reset()'s info is {_kind(info)}, not a dict")
        if check_render:
            self._check_render(env, obs, "reset()")
        return obs

    def _step(self, env: Any, action: Any, t: int, check_render: bool = False) -> tuple:
        out = self.call(f"step() at step {t}", env.step, action)
        if not (isinstance(out, tuple) and len(out) == 5):
            raise Rejected(f"step: step() returned {_kind(out)}, not the 5-tuple "
                           "(obs, reward, terminated, truncated, info)")
        obs, reward, terminated, truncated, info = out
        _check_obs(obs, f"step() at step {t}")
        if not _is_number(reward):
            raise Rejected(f"step: step() at step {t} returned reward {_kind(reward)}, not a "
                           "real number")
        for name, flag in (("terminated", terminated), ("truncated", truncated)):
            if not _is_bool(flag):
                raise Rejected(f"step: step() at step {t} returned {name} {_kind(flag)}, not "
                               "a bool")
        if not isinstance(info, dict):
            raise Rejected(f"step: step()'s info at step {t} is {_kind(info)}, not a dict")
        if check_render:
            self._check_render(env, obs, f"step() at step {t}")
        return obs, float(reward), bool(terminated), bool(truncated), info

    def _check_render(self, env: Any, obs: Any, after: str) -> None:
        import numpy as np

        frame = self.call(f"render() after {after}", env.render)
        if not (isinstance(frame, np.ndarray) and frame.shape == OBSERVATION_SHAPE
                and frame.dtype == np.uint8):
            raise Rejected(f"render: render() after {after} returned {_kind(frame)}; the "
                           f"interface's frames are {OBSERVATION_SHAPE} uint8 arrays")
        if not np.array_equal(frame, obs):
            raise Rejected(f"render: render() after {after} is not the observation it returned")

    # -- episodes -------------------------------------------------------------------------

    def play(self, env: Any, seed: int, policy: Callable[[Any, int, Any], Any], who: str,
             max_steps: int = MAX_STEPS, stop_early: int | None = None,
             record: bool = True) -> _Episode:
        """One episode of ``who`` from ``reset(seed=seed)``: ``policy(env, t, obs)`` gives
        the action of step ``t`` (1-based) from the observation before it. Rejects unbounded
        rewards and an episode that does not end within ``max_steps``; stops after
        ``stop_early`` steps when given. ``record`` keeps each step's frame digest, reward and
        ends (for the invariants and the replay)."""
        import numpy as np

        ep = _Episode(seed)
        obs = self._reset(env, seed)
        if record:
            ep.first = self._frame(ep, obs)
        for t in range(1, max_steps + 1):
            obs, reward, terminated, truncated, info = self._step(env, policy(env, t, obs), t)
            if not math.isfinite(reward):
                raise Rejected(f"reward: step {t} of the episode with seed {seed} returned "
                               f"reward {reward}, not a finite number")
            if abs(reward) > MAX_ABS_REWARD:
                raise Rejected(f"reward: step {t} of the episode with seed {seed} returned "
                               f"reward {reward:g}, beyond the bound ±{MAX_ABS_REWARD:g}")
            ep.length, ep.ret = t, ep.ret + reward
            ep.max_abs_reward = max(ep.max_abs_reward, abs(reward))
            ep.max_reward = max(ep.max_reward, reward)
            if record:
                ep.trace.append((self._frame(ep, obs), reward, terminated, truncated))
            if terminated or truncated:
                ep.terminated, ep.truncated = terminated, truncated
                ep.success = any(bool(info.get(k)) for k in SUCCESS_KEYS
                                 if isinstance(info.get(k), bool | np.bool_))
                return ep
            if stop_early is not None and t >= stop_early:
                return ep
        if stop_early is None:
            raise Rejected(f"termination: {who}'s episode with seed {seed} did not end "
                           f"(terminated or truncated) within {max_steps} steps (MAX_STEPS)")
        return ep

    def _frame(self, ep: _Episode, obs: Any) -> int:
        # Python's hash of the bytes (64-bit SipHash, seeded once per process, so equal
        # within one worker): a sixth of blake2b's cost on an 84x84x3 frame
        d = hash(obs.tobytes())
        ep.frames += 1
        if d not in ep.digests:
            ep.digests.add(d)
            if not self.informative:
                pixels = obs.reshape(-1, 3)
                self.informative = not (pixels == pixels[0]).all()
        return d

    def random_episode(self, i: int) -> _Episode:
        """Random-policy episode ``i`` (seed ``seed + i``), played once."""
        if i not in self._random:
            actions = _random_actions(self.seed, i, MAX_STEPS)
            self._random[i] = (self.play(self.env, self.seed + i,
                                         lambda env, t, obs: actions[t - 1],
                                         "the random policy"),
                               actions)
        return self._random[i][0]

    # -- invariants -----------------------------------------------------------------------

    def stage_invariants(self, stages: Sequence[str]) -> None:
        eps = [self.random_episode(i) for i in range(INVARIANT_EPISODES)]
        distinct = len(set().union(*(e.digests for e in eps)))
        frames = sum(e.frames for e in eps)
        self.stats["invariants"] = {
            "lengths": [e.length for e in eps], "returns": [_r(e.ret) for e in eps],
            "max_abs_reward": _r(max(e.max_abs_reward for e in eps)),
            "distinct_frames": distinct}
        if distinct < MIN_DISTINCT_FRAMES:
            raise Rejected(f"observations: {distinct} distinct frame(s) in {frames} over "
                           f"{len(eps)} random episodes; at least {MIN_DISTINCT_FRAMES} show a "
                           "changing picture")
        if not self.informative:
            raise Rejected("observations: every frame is one flat colour; they carry no "
                           "information")

    # -- determinism ----------------------------------------------------------------------

    def stage_determinism(self, stages: Sequence[str]) -> None:
        first = self.random_episode(0)
        actions = self._random[0][1]
        fresh = self.call("make_env() (a second instance)", self.make)
        for env, which in ((self.env, "the same instance"), (fresh, "a fresh make_env()")):
            again = self.play(env, first.seed, lambda env, t, obs: actions[t - 1], "the replay",
                              max_steps=first.length, stop_early=first.length)
            _compare(first, again, which)
        self.stats["determinism"] = {"steps_compared": first.length, "replays": 2}
        close = getattr(fresh, "close", None)
        if callable(close):
            self.call("close()", close)

    # -- random agent ---------------------------------------------------------------------

    def stage_random_agent(self, stages: Sequence[str]) -> None:
        import numpy as np

        noop = np.zeros(len(ACTION_NVEC), dtype=np.int64)
        dead = []
        for i in range(NOOP_EPISODES):
            ep = self.play(self.env, self.seed + i, lambda env, t, obs: noop, "the no-op policy",
                           stop_early=INSTADEATH_STEPS, record=False)
            dead.append(ep.terminated and ep.length <= INSTADEATH_STEPS)
        eps = [self.random_episode(i) for i in range(RANDOM_EPISODES)]
        returns = [e.ret for e in eps]
        self.stats["random_agent"] = {
            "noop_died_at_once": sum(dead), "returns": [_r(r) for r in returns],
            "lengths": [e.length for e in eps], "mean_return": _r(np.mean(returns)),
            "mean_length": _r(np.mean([e.length for e in eps]))}
        need = math.ceil(INSTA_FRACTION * NOOP_EPISODES - 1e-9)
        if sum(dead) >= need:
            raise Rejected(f"InstaDeath: a no-op policy's episode terminated within "
                           f"{INSTADEATH_STEPS} steps in {sum(dead)} of {NOOP_EPISODES} "
                           "episodes")
        need = math.ceil(INSTA_FRACTION * RANDOM_EPISODES - 1e-9)
        wins = sum(e.success for e in eps)
        if wins >= need:
            raise Rejected(f"InstaWin: random play won (an info success flag) {wins} of "
                           f"{RANDOM_EPISODES} episodes")
        threshold = _reward_threshold(self.env)
        if threshold is not None:
            high = sum(r >= threshold for r in returns)
            if high >= need:
                raise Rejected(f"InstaWin: random play reached the declared reward threshold "
                               f"{threshold:g} in {high} of {RANDOM_EPISODES} episodes")
        if "privileged" in stages and self.make_policy is not None:
            self.report("privileged")  # a hang of the privileged agent is the privileged stage's
            mean = float(np.mean([e.ret for e in self.privileged_episodes()]))
            if mean > 0:
                high = sum(r > 0 and r >= INSTAWIN_RATIO * mean for r in returns)
                if high >= need:
                    raise Rejected(f"InstaWin: random play's return reached "
                                   f"{INSTAWIN_RATIO:.0%} of the privileged agent's mean "
                                   f"({mean:.4g}) in {high} of {RANDOM_EPISODES} episodes")

    # -- privileged -----------------------------------------------------------------------

    def privileged_episodes(self) -> list[_Episode]:
        """The privileged agent's episodes (seeds ``seed + i``), played once; any failure of
        the agent itself is a rejection at the privileged stage."""
        import numpy as np

        if self._privileged is not None:
            return self._privileged
        if self.make_policy is None:
            raise Rejected(f"no privileged agent: {ENV_FILE} defines no PrivilegedPolicy "
                           "class; the difficulty screen needs one", "privileged")
        try:
            policy = self.call("creating the privileged agent", self.make_policy)
        except Rejected as exc:
            raise Rejected(exc.reason, "privileged") from None
        act = getattr(policy, "act", None)
        if not callable(act):
            raise Rejected("privileged agent: it has no act(env) method", "privileged")
        env = self.env

        def choose(e: Any, t: int, obs: Any) -> Any:
            a = self.call(f"PrivilegedPolicy.act at step {t}", act, e)
            arr = np.asarray(a)
            if arr.shape != (len(ACTION_NVEC),) or not np.issubdtype(arr.dtype, np.integer) \
                    or np.any(arr < 0) or np.any(arr >= np.asarray(ACTION_NVEC)):
                raise Rejected(f"privileged agent: act() at step {t} returned {_kind(a)}; "
                               f"expected an integer action within {list(ACTION_NVEC)}",
                               "privileged")
            if not np.array_equal(self.call("render()", e.render), obs):
                raise Rejected(f"privileged agent: act() at step {t} changed the "
                               "environment's state (its frame changed); it plays read-only",
                               "privileged")
            return arr.astype(np.int64)

        try:
            self._privileged = [self.play(env, self.seed + i, choose, "the privileged agent",
                                          record=False)
                                for i in range(PRIVILEGED_EPISODES)]
        except Rejected as exc:
            raise Rejected(exc.reason, "privileged") from None
        return self._privileged

    def stage_privileged(self, stages: Sequence[str]) -> None:
        import numpy as np

        eps = self.privileged_episodes()
        returns = [e.ret for e in eps]
        mean = float(np.mean(returns))
        rand = [self.random_episode(i).ret for i in range(RANDOM_EPISODES)]
        rand_mean = float(np.mean(rand))
        margin = too_hard_margin(rand)
        self.stats["privileged"] = {
            "returns": [_r(r) for r in returns], "lengths": [e.length for e in eps],
            "mean_return": _r(mean), "mean_length": _r(np.mean([e.length for e in eps])),
            "random_mean_return": _r(rand_mean), "margin": _r(margin)}
        if mean < rand_mean + margin:
            raise Rejected(f"too hard: the privileged agent's mean return {mean:.4g} does not "
                           f"beat random play's {rand_mean:.4g} by the margin {margin:.3g}")
        best = max(e.max_reward for e in eps + [self.random_episode(i)
                                                for i in range(RANDOM_EPISODES)])
        if best > 0 and all(e.truncated and not e.terminated
                            and e.ret >= TOO_EASY_SHARE * best * e.length for e in eps):
            raise Rejected(f"too easy: every privileged episode ran to the step cap without "
                           f"failing and collected {TOO_EASY_SHARE:.0%} of the best step "
                           f"reward seen ({best:g}) on every step")
        threshold = _reward_threshold(self.env)
        if threshold is not None and all(r >= threshold for r in returns):
            raise Rejected(f"too easy: every privileged episode reached the declared reward "
                           f"threshold {threshold:g}")


def _compare(first: _Episode, again: _Episode, which: str) -> None:
    if first.first != again.first:
        raise Rejected(f"nondeterministic: reset(seed={first.seed}) gave a different first "
                       f"observation on {which}")
    if again.length != first.length or again.trace != first.trace:
        for t, (a, b) in enumerate(zip(first.trace, again.trace, strict=False), start=1):
            if a != b:
                what = ("observation" if a[0] != b[0] else "reward" if a[1] != b[1]
                        else "episode end")
                raise Rejected(f"nondeterministic: reset(seed={first.seed}) and the same "
                               f"actions gave a different {what} at step {t} on {which}")
        raise Rejected(f"nondeterministic: reset(seed={first.seed}) and the same actions "
                       f"ended after {again.length} steps on {which}, not {first.length}")


def _random_actions(seed: int, episode: int, steps: int) -> Any:
    import numpy as np

    rng = np.random.default_rng([seed, episode])
    return rng.integers(0, ACTION_NVEC, size=(steps, len(ACTION_NVEC)), dtype=np.int64)


def _reward_threshold(env: Any) -> float | None:
    spec = getattr(env, "spec", None)
    t = getattr(spec, "reward_threshold", None) if spec is not None else None
    return float(t) if _is_number(t) and math.isfinite(float(t)) else None


def _check_obs(obs: Any, where: str) -> None:
    import numpy as np

    if not isinstance(obs, np.ndarray):
        raise Rejected(f"observation: {where} returned an observation of type "
                       f"{type(obs).__name__}, not a numpy array")
    if obs.shape != OBSERVATION_SHAPE or obs.dtype != np.uint8:
        raise Rejected(f"observation: {where} returned an observation of shape {obs.shape} "
                       f"and dtype {obs.dtype}; the interface's is {OBSERVATION_SHAPE} uint8")


def _is_number(x: Any) -> bool:
    import numpy as np

    return isinstance(x, int | float | np.integer | np.floating) and not _is_bool(x)


def _is_bool(x: Any) -> bool:
    import numpy as np

    return isinstance(x, bool | np.bool_)


def _kind(x: Any) -> str:
    import numpy as np

    if isinstance(x, np.ndarray):
        return f"an array of shape {x.shape} and dtype {x.dtype}"
    text = repr(x)
    return f"{type(x).__name__} {text[:60]}"


def _r(x: float) -> float:
    return round(float(x), 6)


def _import_file(path: Path) -> Any:
    name = "craft_candidate_env"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
