"""Validation over many candidates: in this process (one sandbox server, candidates one after
another) or on Ray (one actor per worker, each with its own sandbox server), with the same
verdicts either way: a candidate's checks depend only on its folder and seed.

Ray is imported only when it is used. ``ray_address=None`` starts a local Ray runtime with
``workers`` CPUs (and shuts it down after), its workers at nice 0 like this process (Ray's
default is 15; ``RAY_worker_niceness`` set in the environment wins); an address
(``"auto"``, ``"ray://head:10001"``, ``"10.0.0.5:6379"``) joins that cluster, whose nodes
must see the candidate folders at the same paths (a shared filesystem) and have this project
installed. Ray carries task arguments
and results with its own (pickle-based) serialiser between the processes it runs; here they are
JSON text: a folder's path, the limits, the stages, a verdict.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.lab.craft.sandbox import Limits, Sandbox
from trainer.lab.craft.validation import (
    WARM,
    CandidateVerdict,
    check_stages,
    shared_sandbox,
    validate_costed,
)

BACKENDS = ("local", "ray")
MAX_WORKERS = 1024
#: the environment variable of Ray's worker niceness (ray_constants.RAY_WORKER_NICENESS)
WORKER_NICENESS = "RAY_worker_niceness"


@dataclass
class ValidationBatch:
    """The verdicts of one run (in the candidates' order) and what it cost: per-candidate
    worker CPU seconds, the wall seconds of the whole run."""

    verdicts: list[CandidateVerdict]
    cpu_s: list[float]
    wall_s: float
    backend: str
    workers: int
    setup_s: float = 0.0  #: of the wall seconds: starting Ray and its actors
    extra: dict[str, Any] = field(default_factory=dict)


def validate_many(folders: Sequence[Path], *, limits: Limits | None = None,
                  stages: Sequence[str] | None = None, backend: str = "local",
                  workers: int = 1, ray_address: str | None = None,
                  progress: Callable[[int, int], None] | None = None) -> ValidationBatch:
    """Validate every folder in ``folders``: ``backend`` ``"local"`` (sequential, in this
    process's sandbox server) or ``"ray"`` (``workers`` actors; `ray_address` joins a
    cluster). ``progress(done, total)`` is called as verdicts arrive."""
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or \
            not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers = {workers!r}: must be an integer 1..{MAX_WORKERS}")
    run = check_stages(stages)
    folders = [Path(f).resolve() for f in folders]
    if backend == "local":
        return _local(folders, limits, run, progress)
    return _ray(folders, limits, run, workers, ray_address, progress)


def _local(folders: list[Path], limits: Limits | None, stages: tuple[str, ...],
           progress: Callable[[int, int], None] | None) -> ValidationBatch:
    start = time.monotonic()
    verdicts, cpu = [], []
    box = shared_sandbox()  # the server `validate_candidate` uses too: started once per process
    for i, folder in enumerate(folders):
        v, c = validate_costed(folder, limits, stages, box)
        verdicts.append(v)
        cpu.append(c)
        if progress:
            progress(i + 1, len(folders))
    return ValidationBatch(verdicts, cpu, time.monotonic() - start, "local", 1)


class _Validator:
    """A Ray actor's body: one sandbox server, candidates validated one at a time."""

    def __init__(self) -> None:
        self.box = Sandbox(WARM)
        self.box.start()

    def check(self, folder: str, limits: dict[str, Any] | None, stages: Sequence[str]) -> str:
        """The verdict and its CPU seconds, as JSON text (only strings cross Ray)."""
        v, c = validate_costed(Path(folder), Limits(**limits) if limits else None, stages,
                               self.box)
        return json.dumps({"verdict": v.to_json(), "cpu_s": c}, allow_nan=False)

    def close(self) -> None:
        self.box.close()


def _ray(folders: list[Path], limits: Limits | None, stages: tuple[str, ...], workers: int,
         address: str | None, progress: Callable[[int, int], None] | None) -> ValidationBatch:
    import ray
    from ray.util import ActorPool

    start = time.monotonic()
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            # Ray runs its workers at nice 15 unless told otherwise; here they run at 0, as
            # the in-process path does, so they get their share of a machine shared with others
            os.environ.setdefault(WORKER_NICENESS, "0")
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        actor = ray.remote(num_cpus=1)(_Validator)
        actors = [actor.remote() for _ in range(workers)]
        ray.get([a.__ray_ready__.remote() for a in actors])
        setup = time.monotonic() - start
        lim = None if limits is None else {"stage_wall_s": limits.stage_wall_s,
                                           "cpu_s": limits.cpu_s,
                                           "memory_mb": limits.memory_mb}
        pool = ActorPool(actors)
        verdicts, cpu = [], []
        results = pool.map(lambda a, f: a.check.remote(str(f), lim, list(stages)), folders)
        for i, text in enumerate(results):
            doc = json.loads(text)
            verdicts.append(CandidateVerdict(**doc["verdict"]))
            cpu.append(float(doc["cpu_s"]))
            if progress:
                progress(i + 1, len(folders))
        ray.get([a.close.remote() for a in actors])
    finally:
        if started_here:
            ray.shutdown()
    return ValidationBatch(verdicts, cpu, time.monotonic() - start, "ray", workers, setup_s=setup)
