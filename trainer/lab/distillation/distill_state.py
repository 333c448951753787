"""What resuming a ``--teacher state`` run needs: OUT/distill_state/, safetensors, .npy and JSON.

A DAgger student is fitted to everything gathered so far, so its state is the dataset as well
as the weights: ``student.json`` + ``student.safetensors`` (the pixel policy,
`trainer.library.run_files.save_policy`), ``state.safetensors`` (the optimizer's tensors and
the state probe's weights), ``obs.npy``, ``targets.npy`` and ``states.npy`` (the aggregated
dataset, read with ``allow_pickle=False``) and ``state.json`` (format
``pinfactory-distill-state``: the rounds done and their statistics, the teacher's return, both
random generators' states, the wall time and the best evaluation), written last. The dataset
is the bulk (a 84x84 frame stack of 3 is 63.5 kB a sample), so the folder is written only when
a run is interrupted or reaches a ``--checkpoint-every`` mark, is overwritten in place, and is
removed when the run completes. Nothing is unpickled.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.library.training import load_optimizer_layout, optimizer_layout

FOLDER = "distill_state"
FORMAT = "pinfactory-distill-state"
VERSION = 1
MAX_STATE_JSON = 16 << 20
ARRAYS = ("obs", "targets", "states")


@dataclass
class DistillState:
    """A distillation between rounds: ``rounds_done`` rounds (their `RoundStats` as dicts in
    ``history``), the teacher's return and trained steps, the generators' states
    (``bit_generator.state``) of the fitting and of the rollout, the wall time so far and the
    best evaluation (as `trainer.library.training.note_evaluation` keeps it)."""

    rounds_done: int
    history: list[dict[str, Any]]
    teacher_return: float
    teacher_steps: int
    fit_rng: dict[str, Any]
    rollout_rng: dict[str, Any]
    wall_time_s: float
    best: dict[str, Any] | None = None


def distill_state_dir(out: str | Path) -> Path:
    return Path(out) / FOLDER


def has_distill_state(out: str | Path) -> bool:
    """Whether ``out`` holds a resumable distillation state."""
    return (distill_state_dir(out) / "state.json").is_file()


def save_distill_state(out: str | Path, state: DistillState, student: Any, optimizer: Any,
               probe: Any, data: Any) -> Path:
    """Write ``out``/distill_state/ (see the module doc); ``data`` is the
    `trainer.lab.distillation.state_distill.Dataset`. Returns the folder."""
    from safetensors.torch import save_file

    from trainer.library.run_files import save_policy

    d = distill_state_dir(out)
    (d / "state.json").unlink(missing_ok=True)  # a half-written folder is not a state
    d.mkdir(parents=True, exist_ok=True)
    save_policy(student, d / "student")
    tensors: dict[str, Any] = {}
    layout = optimizer_layout(optimizer, "optimizer", tensors)
    for k, v in probe.state_dict().items():
        tensors[f"probe/{k}"] = v.detach().cpu().contiguous()
    save_file(tensors, str(d / "state.safetensors"))
    for name in ARRAYS:
        np.save(d / f"{name}.npy", getattr(data, name)[:data.size], allow_pickle=False)
    doc = {"format": FORMAT, "version": VERSION, **asdict(state), "samples": int(data.size),
           "optimizer": layout}
    (d / "state.json").write_text(json.dumps(doc, indent=1) + "\n")
    return d


def load_distill_state(out: str | Path, student: Any, optimizer: Any, probe: Any,
               data: Any) -> DistillState:
    """Load ``out``/distill_state/ into the student, optimizer, probe and dataset built from the
    run's config; one ValueError line for a state that does not fit them."""
    from safetensors.torch import load_file

    from trainer.library.run_files import load_weights, read_format_json

    d = distill_state_dir(out)
    doc = read_format_json(d / "state.json", FORMAT, VERSION, "a distillation state file",
                           MAX_STATE_JSON)
    load_weights(student.policy, d / "student")
    tensors = load_file(str(d / "state.safetensors"))

    def tensor(key: str) -> Any:
        if key not in tensors:
            raise ValueError(f"{d / 'state.safetensors'}: no tensor {key!r}")
        return tensors[key]

    load_optimizer_layout(optimizer, doc.get("optimizer") or {}, tensor, str(d / "state.json"))
    try:
        probe.load_state_dict({k[len("probe/"):]: v for k, v in tensors.items()
                               if k.startswith("probe/")})
    except RuntimeError as exc:
        raise ValueError(f"{d / 'state.safetensors'}: the state probe does not fit "
                         f"({str(exc).splitlines()[0]})") from None
    samples = doc.get("samples")
    capacity = len(data.obs)
    if not isinstance(samples, int) or not 0 <= samples <= capacity:
        raise ValueError(f"{d / 'state.json'}: samples = {samples!r}: must be an integer in "
                         f"0..{capacity} (this run's dataset)")
    for name in ARRAYS:
        target = getattr(data, name)
        saved = np.load(d / f"{name}.npy", mmap_mode="r", allow_pickle=False)
        if saved.shape != (samples, *target.shape[1:]) or saved.dtype != target.dtype:
            raise ValueError(f"{d / (name + '.npy')}: {saved.dtype}{list(saved.shape)}, the "
                             f"run's dataset takes {target.dtype}{[samples, *target.shape[1:]]}")
        target[:samples] = saved
    data.size = samples
    fields = {k: doc.get(k) for k in DistillState.__dataclass_fields__}
    try:
        return DistillState(**fields)
    except TypeError as exc:
        raise ValueError(f"{d / 'state.json'}: {exc}") from None


def remove_distill_state(out: str | Path) -> None:
    """Drop ``out``/distill_state/ (a completed or forced run has nothing to resume)."""
    shutil.rmtree(distill_state_dir(out), ignore_errors=True)
