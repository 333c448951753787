"""The validation pipeline's gates: each crafted bad environment of ``bad_envs/`` is rejected
at its stage with its reason, a well-behaved one and the families' variants are accepted,
and the pipeline's files (candidate.json, validation.json) read and write as documented."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from trainer.lab.craft.candidates import (
    read_candidate,
    write_candidate,
    write_family_candidates,
)
from trainer.lab.craft.sandbox import Limits, Sandbox
from trainer.lab.craft.validation import (
    CODE_STAGES,
    STAGES,
    WARM,
    CandidateVerdict,
    accepted_ids,
    format_stage_table,
    read_validation,
    stage_counts,
    validate_candidate,
    write_validation,
)

BAD = Path(__file__).resolve().parent / "bad_envs"
LIMITS = Limits(stage_wall_s=10.0, cpu_s=20.0, memory_mb=256)

# env -> (the stage that rejects it, a pattern its reason matches)
EXPECTED = {
    "hang": ("api", r"^timeout: the stage ran past its wall-time limit of 1 s"),
    "crash": ("api", r"^raised: step\(\) at step 3 raised ZeroDivisionError"),
    "segfault": ("api", r"^crashed: killed by SIGSEGV"),
    "syntax_error": ("load", r"^raised: importing env.py raised SyntaxError"),
    "memory_bomb": ("load", r"^memory: ran out of memory"),
    "wrong_spaces": ("api", r"^spaces: observation_space is Box\(0, 255, \(64, 64, 3\)"),
    "wrong_obs": ("api", r"^observation: reset\(seed=7\) .* dtype float32"),
    "nan_reward": ("invariants", r"^reward: step 5 .* reward nan, not a finite number"),
    "unbounded_reward": ("invariants", r"^reward: step 4 .* beyond the bound ±1000"),
    "no_end": ("invariants", r"^termination: the random policy's episode .* within 1000"),
    "static_obs": ("invariants", r"^observations: 1 distinct frame"),
    "nondeterministic": ("determinism", r"^nondeterministic: reset\(seed=7\)"),
    "instadeath": ("random_agent", r"^InstaDeath: a no-op policy's episode terminated "
                                   r"within 10 steps in 3 of 3"),
    "instawin": ("random_agent", r"^InstaWin: random play's return reached 90% of the "
                                 r"privileged agent's mean"),
    "too_hard": ("privileged", r"^too hard: the privileged agent's mean return"),
    "too_easy": ("privileged", r"^too easy: every privileged episode ran to the step cap"),
    "no_privileged": ("privileged", r"^no privileged agent: env.py defines no "
                                    r"PrivilegedPolicy"),
    "cheating_agent": ("privileged", r"^privileged agent: act\(\) at step 1 changed the "
                                     r"environment's state"),
    "network": ("load", r"^refused: import of socket \(network\)"),
    "network_quiet": ("api", r"^refused: import of urllib.request \(network\)"),
    "read_outside": ("api", r"^refused: open '/etc/hostname' for reading \(outside"),
    "write_file": ("load", r"^refused: open 'scores.txt' for writing"),
    "subprocess_call": ("api", r"^refused: starting or signalling a process \(os.system\)"),
}


# bad environments written by the test (a file that does not parse would fail `ruff check`)
INLINE = {"syntax_error": '"""Does not parse."""\n\ndef make_env(:\n    return None\n'}


def code_candidate(root: Path, name: str, seed: int = 7) -> Path:
    """A code candidate folder made of ``bad_envs/<name>.py`` (as env.py) and base.py."""
    folder = root / name
    folder.mkdir(parents=True)
    shutil.copy(BAD / "base.py", folder / "base.py")
    if name in INLINE:
        (folder / "env.py").write_text(INLINE[name])
    else:
        shutil.copy(BAD / f"{name}.py", folder / "env.py")
    write_candidate(folder, {"id": name, "source": "code", "seed": seed})
    return folder


@pytest.fixture(scope="module")
def box():
    with Sandbox(WARM) as b:
        yield b


def test_every_bad_environment_is_in_the_table():
    files = {p.stem for p in BAD.glob("*.py")} - {"base", "good"}
    assert files | set(INLINE) == set(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_gate_rejects_its_bad_environment(name, box, tmp_path):
    stage, pattern = EXPECTED[name]
    limits = Limits(stage_wall_s=1.0, cpu_s=20.0, memory_mb=256) if name == "hang" else LIMITS
    v = validate_candidate(code_candidate(tmp_path, name), limits, sandbox=box)
    assert not v.accepted
    assert (v.stage, v.kind) == (stage, pattern[1:].split(":")[0]), v
    assert re.search(pattern, v.reason), v.reason


def test_a_well_behaved_environment_passes_every_stage(box, tmp_path):
    v = validate_candidate(code_candidate(tmp_path, "good"), LIMITS, sandbox=box)
    assert v.accepted and v.stage == "accepted" and v.reason == ""
    assert set(v.stats) == set(STAGES)
    assert v.stats["privileged"]["mean_return"] > v.stats["random_agent"]["mean_return"]
    # the verdict does not depend on the process that computed it
    assert validate_candidate(code_candidate(tmp_path / "again", "good"), LIMITS, sandbox=box) == v


def test_code_stages_stop_before_the_agents(box, tmp_path):
    v = validate_candidate(code_candidate(tmp_path, "instawin"), LIMITS, CODE_STAGES, sandbox=box)
    assert v.accepted and set(v.stats) == set(CODE_STAGES)
    with pytest.raises(ValueError, match="stage 'speed' is unknown"):
        validate_candidate(tmp_path / "instawin", LIMITS, ["speed"], sandbox=box)


def test_the_families_variants_are_accepted(box, tmp_path):
    # tetris: test_craft_cli.py validates one end to end; catcher's variants run up to
    # 1000-step privileged episodes (its own tests cover it)
    folders = write_family_candidates("maze", 2, tmp_path, seed=0)
    for folder in folders:
        v = validate_candidate(folder, sandbox=box)
        assert v.accepted, v
        assert v.stats["privileged"]["mean_return"] > v.stats["random_agent"]["mean_return"]


def test_a_broken_candidate_file_is_a_load_rejection(box, tmp_path):
    folder = tmp_path / "x1"
    write_candidate(folder, {"id": "x1", "source": "family", "family": "tetris",
                             "params": {"width": 99}, "seed": 1})
    v = validate_candidate(folder, sandbox=box)
    assert (v.stage, v.kind) == ("load", "raised")
    assert "make_env() raised ValueError: tetris parameter" in v.reason
    write_candidate(folder, {"id": "x1", "source": "family", "family": "pong", "params": {},
                             "seed": 1}, overwrite=True)
    v = validate_candidate(folder, sandbox=box)
    assert v.stage == "load" and v.reason.startswith("family: 'pong' is not a family")
    (folder / "candidate.json").write_text("{")
    v = validate_candidate(folder, sandbox=box)
    assert v.stage == "load" and "not JSON" in v.reason


@pytest.mark.parametrize("doc, message", [
    ({"id": "a b", "source": "code", "seed": 1}, r"id = 'a b': must be 1-128 letters"),
    ({"id": "other", "source": "code", "seed": 1}, r"differs from its folder's name 'c1'"),
    ({"id": "c1", "source": "llm", "seed": 1}, r"source = 'llm': must be one of family, code"),
    ({"id": "c1", "source": "code", "seed": -1}, r"seed = -1: must be an integer 0..2147483647"),
    ({"id": "c1", "source": "code", "seed": True}, r"seed = True"),
    ({"id": "c1", "source": "family", "params": {}, "seed": 1}, r"family = None"),
    ({"id": "c1", "source": "family", "family": "tetris", "seed": 1}, r"params = None"),
    ({"id": "c1", "source": "code", "family": "tetris", "seed": 1}, r"a code candidate has no"),
])
def test_read_candidate_names_the_field_value_and_rule(tmp_path, doc, message):
    write_candidate(tmp_path / "c1", doc)
    with pytest.raises(ValueError, match=message):
        read_candidate(tmp_path / "c1")


def test_family_candidates_are_reproducible_and_independent_of_count(tmp_path):
    a = write_family_candidates("tetris", 3, tmp_path / "a", seed=5)
    b = write_family_candidates("tetris", 5, tmp_path / "b", seed=5)
    c = write_family_candidates("tetris", 3, tmp_path / "c", seed=6)
    for fa, fb in zip(a, b[:3], strict=True):
        assert (fa / "candidate.json").read_text() == (fb / "candidate.json").read_text()
    assert read_candidate(a[0]).params != read_candidate(c[0]).params
    assert len({read_candidate(f).seed for f in b}) == 5
    with pytest.raises(FileExistsError, match="give an empty output directory"):
        write_family_candidates("tetris", 3, tmp_path / "a", seed=5)
    with pytest.raises(ValueError, match="family = 'pong': unknown"):
        write_family_candidates("pong", 3, tmp_path / "d", seed=5)


def test_validation_json_and_the_stage_table(tmp_path):
    verdicts = [CandidateVerdict("a", True, "accepted", "", {}),
                CandidateVerdict("b", False, "api", "spaces: wrong", {}),
                CandidateVerdict("c", False, "random_agent", "InstaWin: easy", {}),
                CandidateVerdict("d", False, "random_agent", "InstaDeath: dead", {}),
                CandidateVerdict("e", True, "accepted", "", {"privileged": {"mean_return": 1.5}})]
    rows = stage_counts(verdicts)
    assert [(r["stage"], r["input"], r["output"]) for r in rows] == [
        ("load", 5, 5), ("api", 5, 4), ("invariants", 4, 4), ("determinism", 4, 4),
        ("random_agent", 4, 2), ("privileged", 2, 2)]
    text = format_stage_table(verdicts)
    assert "api                  5       4      80.0%" in text
    assert "overall              5       2      40.0%" in text
    assert "random_agent/InstaWin 1" in text
    path = write_validation(tmp_path, verdicts)
    doc = json.loads(path.read_text())
    assert doc["format"] == "pinfactory-craft-validation" and doc["version"] == 1
    assert doc["stages"] == rows
    assert read_validation(tmp_path) == verdicts
    assert accepted_ids(tmp_path) == ["a", "e"]
    doc["version"] = 2
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="version 2, this pinfactory reads 1"):
        accepted_ids(tmp_path)
