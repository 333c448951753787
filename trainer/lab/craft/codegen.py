"""The code-generation generator (thesis §6.3): idea -> brief -> code -> test and repair.

For each idea of `trainer.lab.craft.ideas`, a chat model at an OpenAI-compatible endpoint
(`trainer.lab.craft.chat`) is asked, in turn:

1. **brief**: a design specification of the game under the fixed interface of
   `trainer.lab.craft.interface` (84x84x3 RGB observations, ``MultiDiscrete([5, 2, 2])``,
   ``MAX_STEPS``, determinism under ``reset(seed=...)``);
2. **viability**: a critique of that brief for internal consistency and implementability,
   ending in a ``VERDICT: VIABLE`` or ``VERDICT: NOT VIABLE - reason`` line;
3. **code**: one file ``env.py`` defining ``make_env()`` (and optionally ``PrivilegedPolicy``),
   taken from the answer's Python code block and written as a candidate folder
   (``candidate.json`` with source ``"code"``, ``env.py``, ``idea.txt``, ``brief.md``);
4. **test and repair**: the code-level validation stages
   (`trainer.lab.craft.validation.CODE_STAGES`, run in the validation sandbox's subprocess:
   generated code never runs in this process), and up to ``repairs`` (3) repair requests,
   each given the brief, the current file and the failing stage's message, asking for the
   whole corrected file.

Counts per stage, as the thesis's Table 6.1 (ideas, briefs passing viability, code that loads,
code passing the tests at each repair attempt), go to ``OUT/codegen.json`` (updated after each
idea) and are returned by `generate_from_endpoint`. Code that does not load at its first
generation is a code-generation failure (Table 6.1's S3) and is not repaired; the repair loop
takes code that loads and fails a later stage (S4).

Candidates that pass stay as ``OUT/<id>/``, ready for ``pinfactory craft validate OUT``
(which adds the agent-based stages); the others are moved to ``OUT/rejected/<id>/`` with
what they got to. Each folder keeps ``chat.jsonl`` (every request's messages and answer) and
``attempts.jsonl`` (each attempt's verdict), so accepted environments can be paired with their
prompts. The API key, when there is one, is only ever in a request's header.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trainer.lab.craft.candidates import MAX_SEED, candidate_seed, write_candidate
from trainer.lab.craft.chat import ChatClient, ChatReply
from trainer.lab.craft.ideas import STRATEGIES, Idea, sample_ideas
from trainer.lab.craft.interface import ACTION_NVEC, MAX_STEPS, OBSERVATION_SHAPE
from trainer.lab.craft.validation import CODE_STAGES, CandidateVerdict, Limits, validate_candidate

log = logging.getLogger(__name__)

CODEGEN_FILE = "codegen.json"
CODEGEN_FORMAT = "pinfactory-craft-codegen"
CODEGEN_VERSION = 1
REJECTED_DIR = "rejected"
MAX_REPAIRS = 10
MAX_COUNT = 1_000_000
MAX_CODE_BYTES = 512 << 10
_TRACEBACK_CHARS = 4000

# What an idea's candidate ended as (``candidates[i].outcome`` in codegen.json).
OUTCOMES = ("accepted", "viability", "no_code", "load", "unfixed")

SYSTEM_PROMPT = ("You design and implement small, self-contained video games as Gymnasium "
                 "environments for reinforcement-learning research. You follow the "
                 "interface you are given exactly.")

ARROWS = "0 none, 1 up, 2 down, 3 left, 4 right"


def interface_spec() -> str:
    """The fixed interface, as every prompt states it (from `trainer.lab.craft.interface`)."""
    h, w, c = OBSERVATION_SHAPE
    return (
        f"- Observations: a {h}x{w}x{c} uint8 RGB image of the whole game screen "
        f"(gymnasium.spaces.Box(0, 255, ({h}, {w}, {c}), numpy.uint8)), returned by reset() "
        "and step(); render() returns the same frame (render_mode \"rgb_array\").\n"
        f"- Actions: gymnasium.spaces.MultiDiscrete({list(ACTION_NVEC)}): action[0] is the "
        f"arrow ({ARROWS}), action[1] is button A and action[2] button B "
        "(0 released, 1 pressed).\n"
        "- Episodes: terminated by the game's own win or loss; truncated after at most "
        f"{MAX_STEPS} steps.\n"
        "- Determinism: reset(seed=s) followed by the same actions gives the same "
        "observations, rewards and ends, byte for byte; all randomness comes from "
        "self.np_random after super().reset(seed=seed).\n"
        "- Rewards: finite floats, bounded per step; a random player must neither win at once "
        "nor lose at once.\n"
        "- Observations change with play and show the state the player needs.\n"
        "- Code: Python with numpy and gymnasium only (and the standard library's math); no "
        "files, network, threads, subprocesses or global state.")


def brief_messages(idea: Idea) -> list[dict[str, str]]:
    """The brief request: the idea, the interface, and the headings the brief must cover."""
    return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": (
        "Write a design brief for a game environment from this idea.\n\n"
        f"IDEA\n{idea.text}\n\n"
        f"The environment must meet this fixed interface:\n{interface_spec()}\n\n"
        "Cover, under these headings: Core mechanics; Objects and state; Visual design "
        "(colours and sizes in pixels of the 84x84 frame); Controls (the arrow and both "
        "buttons); Rewards; Termination (win, loss, the step cap); Numerical parameters. Be "
        "concrete: give every number an implementation needs.")}]


def viability_messages(brief: str) -> list[dict[str, str]]:
    """The viability check: a critique of ``brief`` ending in one VERDICT line."""
    return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": (
        "Critique this design brief for internal consistency and implementability under "
        f"the interface below.\n\nINTERFACE\n{interface_spec()}\n\nBRIEF\n{brief}\n\n"
        "List any impossible physics, contradictory win or loss conditions, controls that do "
        "not fit the action space, and anything the interface forbids. Then end with exactly "
        "one line, either\nVERDICT: VIABLE\nor\nVERDICT: NOT VIABLE - <one-sentence reason>")}]


def _file_rules() -> str:
    return (
        "Write one Python file, env.py, that:\n"
        "- defines make_env() returning a new gymnasium.Env with render_mode \"rgb_array\";\n"
        "- implements reset(seed=None, options=None) -> (obs, info) calling "
        "super().reset(seed=seed), step(action) -> (obs, reward, terminated, truncated, info) "
        "and render() -> the current frame;\n"
        "- may define a class PrivilegedPolicy with act(self, env) -> numpy int64 array of "
        "shape (3,), choosing a good action from env.unwrapped's internal state without "
        "changing it;\n"
        f"- meets the interface:\n{interface_spec()}\n\n"
        "Answer with the whole file in one ```python code block.")


def code_messages(brief: str) -> list[dict[str, str]]:
    """The code request: ``brief`` implemented as ``env.py``."""
    return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": (
        f"Implement this design brief.\n\nBRIEF\n{brief}\n\n{_file_rules()}")}]


def failure_text(verdict: CandidateVerdict) -> str:
    """What a repair request is told of a failing ``verdict``: its stage, reason, traceback."""
    text = f"stage {verdict.stage!r} failed: {verdict.reason}"
    tb = verdict.stats.get("traceback") if isinstance(verdict.stats, dict) else None
    if isinstance(tb, str) and tb.strip() and tb.strip() not in verdict.reason:
        text += f"\n\nTraceback:\n{tb.strip()[-_TRACEBACK_CHARS:]}"
    return text


def repair_messages(brief: str, code: str, failure: str, attempt: int) -> list[dict[str, str]]:
    """Repair request ``attempt``: the brief, the current file and the failing test's message."""
    return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": (
        f"The file env.py below implements the brief that follows it, and fails its tests "
        f"(repair attempt {attempt}).\n\nFAILURE\n{failure}\n\n"
        f"CURRENT env.py\n```python\n{code}\n```\n\nBRIEF\n{brief}\n\n"
        "Fix the failure while keeping the design's intent. " + _file_rules())}]


_THINK = re.compile(r"<think>.*?(</think>|$)", re.S | re.I)
_FENCE = re.compile(r"```[ \t]*([^\n`]*)\n(.*?)(?:```|\Z)", re.S)
_VERDICT = re.compile(r"^[\s*#>_`]*verdict\s*[:\-]\s*[*_`]*\s*(not\s+viable|viable)\b[*_`]*"
                      r"\s*[-:\u2013\u2014]?\s*(.*)$", re.I | re.M)


def strip_thinking(text: str) -> str:
    """``text`` without ``<think>...</think>`` sections (reasoning models' notes)."""
    return _THINK.sub("", text)


def parse_verdict(text: str) -> tuple[bool, str]:
    """(viable, reason) from a critique's last VERDICT line; no such line is not viable."""
    matches = list(_VERDICT.finditer(strip_thinking(text)))
    if not matches:
        return False, "the critique ends in no VERDICT line"
    last = matches[-1]
    viable = not last.group(1).lower().startswith("not")
    reason = last.group(2).strip().strip("*_` ") or ("viable" if viable else "no reason given")
    return viable, reason


def extract_code(text: str) -> str | None:
    """The ``env.py`` in an answer: the longest Python code block defining ``make_env``.

    Blocks tagged with another language are skipped; an answer with no block at all that
    defines ``make_env`` at the start of a line is taken whole. None when nothing fits.
    """
    text = strip_thinking(text)
    blocks = []
    for m in _FENCE.finditer(text):
        info, body = m.group(1).strip().lower(), m.group(2)
        lang = info.split()[0] if info else ""
        if lang and lang not in ("python", "py", "python3", "env.py") and "env.py" not in info:
            continue
        if re.search(r"^def make_env\s*\(", body, re.M):
            blocks.append(body)
    if blocks:
        return max(blocks, key=len).strip("\n") + "\n"
    if "```" not in text and re.search(r"^def make_env\s*\(", text, re.M):
        return text.strip("\n") + "\n"
    return None


@dataclass
class CodegenConfig:
    """The requests' settings (defaults suit a local 7B-30B code model)."""

    temperature_brief: float = 0.8
    temperature_code: float = 0.2
    max_tokens_brief: int = 4096
    max_tokens_viability: int = 1024
    max_tokens_code: int = 16384
    timeout_s: float = 1800.0  #: per request: a local model writing 1,000 lines is slow
    strategies: tuple[str, ...] = STRATEGIES


@dataclass
class _Record:
    """One idea's way through the loop (a row of codegen.json's ``candidates``)."""

    id: str
    idea_index: int
    idea_hash: str
    strategy: str
    seed: int
    outcome: str = ""
    viable: bool | None = None
    viability_reason: str = ""
    loads: bool | None = None
    repairs_used: int = 0
    stage: str = ""
    reason: str = ""
    attempts: list[dict[str, Any]] = field(default_factory=list)
    folder: str = ""


class _Run:
    """One generation run: the client, the output folder and the counts so far."""

    def __init__(self, client: ChatClient, out: Path, seed: int, repairs: int,
                 config: CodegenConfig, limits: Limits | None,
                 progress: Callable[[str], None] | None) -> None:
        self.client, self.out, self.seed, self.repairs = client, out, seed, repairs
        self.config, self.limits, self.progress = config, limits, progress
        self.records: list[_Record] = []
        self.started = time.monotonic()

    # -------------------------------------------------------------- requests and files

    def _ask(self, folder: Path, step: str, messages: list[dict[str, str]], *,
             temperature: float, max_tokens: int, seed: int) -> ChatReply:
        t0 = time.monotonic()
        reply = self.client.complete(messages, temperature=temperature, seed=seed,
                                     max_tokens=max_tokens)
        entry = {"step": step, "messages": messages, "reply": reply.content,
                 "finish_reason": reply.finish_reason, "usage": reply.usage,
                 "seconds": round(time.monotonic() - t0, 3)}
        with open(folder / "chat.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")
        return reply

    def _test(self, folder: Path, rec: _Record, code: str | None, attempt: int,
              note: str = "") -> CandidateVerdict | None:
        """Write ``code`` as env.py and run the code stages; None when there is no code."""
        entry: dict[str, Any] = {"attempt": attempt}
        if code is None:
            entry.update(accepted=False, stage="no_code",
                         reason="the answer holds no ```python block defining make_env()")
            verdict = None
        elif len(code.encode()) > MAX_CODE_BYTES:
            entry.update(accepted=False, stage="no_code",
                         reason=f"code of {len(code.encode())} bytes, over MAX_CODE_BYTES "
                                f"{MAX_CODE_BYTES}")
            verdict = None
        else:
            (folder / "env.py").write_text(code)
            (folder / "attempts").mkdir(exist_ok=True)
            (folder / "attempts" / f"env.{attempt}.py").write_text(code)
            verdict = validate_candidate(folder, limits=self.limits, stages=CODE_STAGES)
            entry.update(accepted=verdict.accepted, stage=verdict.stage, reason=verdict.reason,
                         sha256=hashlib.sha256(code.encode()).hexdigest())
        if note:
            entry["reason"] = f"{entry['reason']} ({note})"
        rec.attempts.append(entry)
        with open(folder / "attempts.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")
        rec.stage, rec.reason = entry["stage"], entry["reason"]
        return verdict

    # -------------------------------------------------------------- one idea

    def one(self, idea: Idea) -> _Record:
        """Take ``idea`` through brief, viability, code and the repair loop."""
        cfg = self.config
        rec = _Record(id=f"code-{idea.index:05d}", idea_index=idea.index, idea_hash=idea.hash,
                      strategy=idea.strategy, seed=candidate_seed(self.seed, idea.index))
        folder = self.out / rec.id
        folder.mkdir(parents=True)
        (folder / "idea.txt").write_text(idea.text + "\n")
        ask_seed = rec.seed
        brief_reply = self._ask(folder, "brief", brief_messages(idea),
                                temperature=cfg.temperature_brief,
                                max_tokens=cfg.max_tokens_brief, seed=ask_seed)
        brief = strip_thinking(brief_reply.content).strip()
        (folder / "brief.md").write_text(brief + "\n")
        critique = self._ask(folder, "viability", viability_messages(brief),
                             temperature=0.0, max_tokens=cfg.max_tokens_viability,
                             seed=_seed(ask_seed, 1))
        (folder / "viability.txt").write_text(critique.content.strip() + "\n")
        rec.viable, rec.viability_reason = parse_verdict(critique.content)
        if not brief:
            rec.viable, rec.viability_reason = False, "the brief is empty"
        if not rec.viable:
            rec.outcome, rec.stage, rec.reason = "viability", "viability", rec.viability_reason
            return self._finish(rec, folder)
        # candidate.json, written once the brief is viable
        write_candidate(folder, {"id": rec.id, "source": "code", "seed": rec.seed,
                                 "generator": {"name": "codegen", "seed": self.seed,
                                               "index": idea.index, "model": self.client.model,
                                               "strategy": idea.strategy,
                                               "idea_hash": idea.hash}})
        reply = self._ask(folder, "code", code_messages(brief), temperature=cfg.temperature_code,
                          max_tokens=cfg.max_tokens_code, seed=_seed(ask_seed, 2))
        code = extract_code(reply.content)
        verdict = self._test(folder, rec, code, 0, _cut_note(reply))
        if verdict is None or verdict.stage == "load":
            rec.loads = False
            rec.outcome = "no_code" if verdict is None else "load"
            return self._finish(rec, folder)
        rec.loads = True
        for attempt in range(1, self.repairs + 1):
            if verdict is not None and verdict.accepted:
                break
            failure = (failure_text(verdict) if verdict is not None
                       else f"stage 'no_code' failed: {rec.reason}")
            current = (folder / "env.py").read_text()
            reply = self._ask(folder, f"repair-{attempt}",
                              repair_messages(brief, current, failure, attempt),
                              temperature=cfg.temperature_code, max_tokens=cfg.max_tokens_code,
                              seed=_seed(ask_seed, 2 + attempt))
            rec.repairs_used = attempt
            verdict = self._test(folder, rec, extract_code(reply.content), attempt,
                                 _cut_note(reply))
        rec.outcome = "accepted" if verdict is not None and verdict.accepted else "unfixed"
        return self._finish(rec, folder)

    def _finish(self, rec: _Record, folder: Path) -> _Record:
        if rec.outcome == "accepted":
            rec.stage, rec.reason = "accepted", ""
            rec.folder = rec.id
        else:
            target = self.out / REJECTED_DIR / rec.id
            target.parent.mkdir(exist_ok=True)
            shutil.move(str(folder), str(target))
            rec.folder = f"{REJECTED_DIR}/{rec.id}"
        self.records.append(rec)
        line = (f"{rec.id}: {rec.outcome}"
                + (f" after {rec.repairs_used} repair(s)" if rec.loads else "")
                + (f" ({rec.stage}: {rec.reason})" if rec.outcome != "accepted" else ""))
        log.info("%s", line)
        if self.progress is not None:
            self.progress(line)
        return rec

    # -------------------------------------------------------------- counts

    def counts(self, count: int, error: str | None = None) -> dict[str, Any]:
        """codegen.json's document for the ideas done so far."""
        recs = self.records
        viable = sum(1 for r in recs if r.viable)
        loads = sum(1 for r in recs if r.loads)
        passed = sum(1 for r in recs if r.outcome == "accepted")
        by_attempt = {f"attempt_{k}": sum(1 for r in recs if r.outcome == "accepted"
                                          and r.repairs_used == k)
                      for k in range(self.repairs + 1)}
        unfixed: dict[str, int] = {}
        for r in recs:
            if r.outcome == "unfixed":
                unfixed[r.stage] = unfixed.get(r.stage, 0) + 1
        failing_first = sum(1 for r in recs if r.loads and r.attempts
                            and not r.attempts[0]["accepted"])
        passing = {"initial": by_attempt["attempt_0"], "failing_initially": failing_first}
        for k in range(1, self.repairs + 1):
            passing[f"fixed_by_repair_{k}"] = by_attempt[f"attempt_{k}"]
        passing["unfixed"] = sum(unfixed.values())
        done = len(recs)

        def row(stage: str, given: int | None, out: int) -> dict[str, Any]:
            rate = None if not given else round(out / given, 4)
            return {"stage": stage, "input": given, "output": out, "pass_rate": rate}

        doc = {
            "format": CODEGEN_FORMAT, "version": CODEGEN_VERSION,
            "endpoint": self.client.url, "model": self.client.model, "seed": self.seed,
            "count": count, "done": done, "repairs": self.repairs,
            "code_stages": list(CODE_STAGES),
            "stages": [row("ideas", None, done), row("briefs", done, viable),
                       row("code", viable, loads), row("tests", loads, passed)],
            "tests": passing,
            "rejections": {
                "viability": sum(1 for r in recs if r.outcome == "viability"),
                "no_code": sum(1 for r in recs if r.outcome == "no_code"),
                "load": sum(1 for r in recs if r.outcome == "load"),
                "unfixed": dict(sorted(unfixed.items())),
            },
            "overall": row("overall", done, passed),
            "requests": self.client.requests,
            "seconds": round(time.monotonic() - self.started, 3),
            "accepted_ids": [r.id for r in recs if r.outcome == "accepted"],
            "candidates": [asdict(r) for r in recs],
        }
        if error is not None:
            doc["error"] = error
        return doc

    def write_counts(self, count: int, error: str | None = None) -> dict[str, Any]:
        """Write codegen.json (whole or not at all) and return its document."""
        doc = self.counts(count, error)
        path = self.out / CODEGEN_FILE
        tmp = path.with_name(f".{CODEGEN_FILE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        os.replace(tmp, path)
        return doc


def _seed(base: int, step: int) -> int:
    """The seed of request ``step`` of a candidate whose seed is ``base`` (kept in 31 bits)."""
    return (base + step) % (MAX_SEED + 1)


def _cut_note(reply: ChatReply) -> str:
    return "the answer stopped at max_tokens" if reply.finish_reason == "length" else ""


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{name} {value!r}: must be an integer in [{lo}, {hi}]")
    return value


def generate(client: ChatClient, ideas: Sequence[Idea], out: Path, seed: int,
             repairs: int = 3, *, config: CodegenConfig | None = None,
             limits: Limits | None = None,
             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the loop for ``ideas`` against ``client``, writing candidates and codegen.json.

    A chat failure (`trainer.lab.craft.chat.ChatError`) stops the run: codegen.json then
    records the ideas done and the error, and the error is raised.
    """
    repairs = _check_int("repairs", repairs, 0, MAX_REPAIRS)
    seed = _check_int("seed", seed, 0, MAX_SEED)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    taken = [p for p in (out / f"code-{i.index:05d}" for i in ideas) if p.exists()]
    taken += [p for p in (out / REJECTED_DIR / f"code-{i.index:05d}" for i in ideas)
              if p.exists()]
    if taken:
        raise ValueError(f"out {out}: already holds {taken[0].name} (and {len(taken) - 1} "
                         "more); give an empty or new folder")
    run = _Run(client, out, seed, repairs, config or CodegenConfig(), limits, progress)
    run.write_counts(len(ideas))
    for idea in ideas:
        try:
            run.one(idea)
        except Exception as exc:
            run.write_counts(len(ideas), error=str(exc))
            raise
        run.write_counts(len(ideas))
    return run.write_counts(len(ideas))


def generate_from_endpoint(endpoint: str, model: str, count: int, out: Path, seed: int,
                           repairs: int = 3, api_key_env: str | None = None, *,
                           config: CodegenConfig | None = None, limits: Limits | None = None,
                           progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """``count`` ideas from ``seed`` through the loop against ``model`` at ``endpoint``.

    ``endpoint`` is an OpenAI-compatible server (``http://127.0.0.1:8080`` for llama.cpp,
    ``http://127.0.0.1:11434/v1`` for Ollama); ``api_key_env`` names the environment
    variable holding its key, if it needs one. Returns codegen.json's document: the counts
    per stage (``stages``, as Table 6.1), the passes per repair attempt (``tests``), the
    rejections, and one row per idea (``candidates``).
    """
    count = _check_int("count", count, 1, MAX_COUNT)
    config = config or CodegenConfig()
    client = ChatClient(endpoint, model, api_key_env=api_key_env, timeout_s=config.timeout_s)
    ideas = sample_ideas(count, seed, config.strategies)
    return generate(client, ideas, Path(out), seed, repairs, config=config, limits=limits,
                    progress=progress)
