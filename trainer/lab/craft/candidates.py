"""Candidates: the folders every generator writes and the validation pipeline reads.

A candidate is a folder ``<dir>/<id>/`` holding ``candidate.json``::

    {"format": "pinfactory-craft-candidate", "version": 1, "id": "tetris-00042",
     "source": "family", "family": "tetris", "params": {...}, "seed": 1234567}

``source`` is ``"family"`` (a procedural family's variant: ``family`` names one of
`trainer.lab.craft.families.FAMILIES`, ``params`` are its parameters) or ``"code"`` (the
folder's ``env.py`` defines ``make_env() -> gymnasium.Env`` and, optionally, a class
``PrivilegedPolicy`` whose ``act(self, env)`` returns an action). ``seed`` is the first
episode seed the pipeline and the rollouts use for this candidate. Other keys (``idea``,
``model``, ``repairs``, ...) are kept by the generators as a record and ignored here, and so
are other files (``idea.txt``, ``brief.md``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainer.lab.craft.interface import CANDIDATE_FILE, CANDIDATE_FORMAT, CANDIDATE_VERSION
from trainer.library.run_files import read_format_json

SOURCES = ("family", "code")
ENV_FILE = "env.py"
#: candidate.json larger than this is refused (parameters are a few hundred bytes)
MAX_CANDIDATE_BYTES = 1 << 20
#: seeds (and the episode seeds ``seed + i`` derived from them) stay in the 32-bit range
#: that every seeding API accepts
MAX_SEED = 2**31 - 1
#: candidates one `write_family_candidates` call may write
MAX_COUNT = 1_000_000
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


@dataclass(frozen=True)
class Candidate:
    """One candidate as its ``candidate.json`` describes it (`read_candidate`)."""

    id: str
    source: str  #: "family" or "code"
    family: str | None  #: the family's name (family candidates only)
    params: dict[str, Any] | None  #: the family's parameters (family candidates only)
    seed: int
    folder: Path
    meta: dict[str, Any] = field(default_factory=dict, compare=False)  #: the other keys


def read_candidate(folder: Path) -> Candidate:
    """The candidate in ``folder``; one ValueError line naming the field, its value and the
    rule otherwise (FileNotFoundError when there is no ``candidate.json``)."""
    folder = Path(folder)
    path = folder / CANDIDATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{folder}: no {CANDIDATE_FILE}; not an ENV-CRAFT candidate")
    doc = read_format_json(path, CANDIDATE_FORMAT, CANDIDATE_VERSION, "an ENV-CRAFT candidate",
                           max_bytes=MAX_CANDIDATE_BYTES)
    cid = doc.get("id")
    if not isinstance(cid, str) or not ID_PATTERN.fullmatch(cid):
        raise ValueError(f"{path}: id = {cid!r}: must be 1-128 letters, digits, '.', '_' or "
                         "'-', starting with a letter or digit")
    if cid != folder.name:
        raise ValueError(f"{path}: id = {cid!r} differs from its folder's name "
                         f"{folder.name!r}; a candidate lives in <dir>/<id>/")
    source = doc.get("source")
    if source not in SOURCES:
        raise ValueError(f"{path}: source = {source!r}: must be one of {', '.join(SOURCES)}")
    seed = doc.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"{path}: seed = {seed!r}: must be an integer 0..{MAX_SEED}")
    family, params = doc.get("family"), doc.get("params")
    if source == "family":
        if not isinstance(family, str) or not family:
            raise ValueError(f"{path}: family = {family!r}: a family candidate names its "
                             "family (a string)")
        if not isinstance(params, dict):
            raise ValueError(f"{path}: params = {_short(params)}: a family candidate's "
                             "parameters are a JSON object")
    else:
        for name, value in (("family", family), ("params", params)):
            if value is not None:
                raise ValueError(f"{path}: {name} = {_short(value)}: a code candidate has no "
                                 f"{name} (its {ENV_FILE} is the environment)")
    known = {"format", "version", "id", "source", "family", "params", "seed"}
    return Candidate(cid, source, family, params, seed, folder,
                     {k: v for k, v in doc.items() if k not in known})


def candidate_folders(directory: Path) -> list[Path]:
    """The candidate folders directly under ``directory`` (those with a ``candidate.json``),
    in name order; ValueError when there are none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory of candidates")
    found = sorted(p for p in directory.iterdir() if (p / CANDIDATE_FILE).is_file())
    if not found:
        raise ValueError(f"{directory}: holds no candidate folders (<id>/{CANDIDATE_FILE}); "
                         "make some with `pinfactory craft generate`")
    return found


def candidate_seed(seed: int, index: int) -> int:
    """Candidate ``index``'s episode seed for a generator run with ``seed``."""
    return int(np.random.SeedSequence([seed, index, 1]).generate_state(1)[0]) % (MAX_SEED + 1)


def write_candidate(folder: Path, doc: dict[str, Any], *, overwrite: bool = False) -> Path:
    """Write ``doc`` (without ``format``/``version``, which this adds) as ``folder``'s
    ``candidate.json``, creating ``folder``; FileExistsError when one is there already and
    not ``overwrite``. Returns the folder."""
    folder = Path(folder)
    path = folder / CANDIDATE_FILE
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; give an empty output directory (or --force)")
    body = {"format": CANDIDATE_FORMAT, "version": CANDIDATE_VERSION, **doc}
    try:
        text = json.dumps(body, indent=1, sort_keys=False, allow_nan=False) + "\n"
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not JSON-serialisable ({exc})") from None
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return folder


def write_family_candidates(family: str, count: int, out: Path, seed: int, *,
                            overwrite: bool = False) -> list[Path]:
    """Write ``count`` variants of ``family`` under ``out`` (``<family>-00000`` ...): variant
    ``i``'s parameters are drawn by the family from a generator seeded with ``(seed, i)``, so
    the same arguments write the same files, and a variant does not depend on ``count``."""
    from trainer.lab.craft.families import FAMILIES

    if family not in FAMILIES:
        raise ValueError(f"family = {family!r}: unknown; the families are "
                         f"{', '.join(sorted(FAMILIES))}")
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_COUNT:
        raise ValueError(f"count = {count!r}: must be an integer 1..{MAX_COUNT}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed = {seed!r}: must be an integer 0..{MAX_SEED}")
    fam = FAMILIES[family]
    width = max(5, len(str(count - 1)))
    ids = [f"{family}-{i:0{width}d}" for i in range(count)]
    out = Path(out)
    if not overwrite:
        for cid in ids:
            if (out / cid / CANDIDATE_FILE).exists():
                raise FileExistsError(f"{out / cid / CANDIDATE_FILE} exists; give an empty "
                                      "output directory (or --force)")
    folders = []
    for i, cid in enumerate(ids):
        params = fam.sample_params(np.random.default_rng([seed, i]))
        folders.append(write_candidate(out / cid, {
            "id": cid, "source": "family", "family": family, "params": params,
            "seed": candidate_seed(seed, i), "generator": {"seed": seed, "index": i}},
            overwrite=True))
    return folders


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def candidate_factories(candidate: Candidate) -> tuple[Callable[[], Any],
                                                       Callable[[], Any] | None]:
    """(make_env, make_policy) of ``candidate`` in this process: a family's, or a code
    candidate's ``make_env`` and ``PrivilegedPolicy`` (None when it has none). A code
    candidate's ``env.py`` is imported here, outside the sandbox: only for code that passed
    validation and that you trust (its rollouts, `pinfactory craft rollouts --trust-code`)."""
    if candidate.source == "family":
        from trainer.lab.craft.families import FAMILIES

        if candidate.family not in FAMILIES:
            raise ValueError(f"candidate {candidate.id}: family = {candidate.family!r}: "
                             f"unknown; the families are {', '.join(sorted(FAMILIES))}")
        fam, params = FAMILIES[candidate.family], candidate.params or {}
        return (lambda: fam.make_env(params)), (lambda: fam.privileged_policy(params))
    import importlib.util

    path = candidate.folder / ENV_FILE
    if not path.is_file():
        raise FileNotFoundError(f"candidate {candidate.id}: no {ENV_FILE} in {candidate.folder}")
    name = f"craft_candidate_{re.sub(r'[^A-Za-z0-9_]', '_', candidate.id)}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    make = getattr(module, "make_env", None)
    if not callable(make):
        raise ValueError(f"candidate {candidate.id}: {ENV_FILE} defines no make_env()")
    policy = getattr(module, "PrivilegedPolicy", None)
    return make, policy if callable(policy) else None
