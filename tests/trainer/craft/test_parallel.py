"""Validation on Ray (a local runtime, two workers) gives the verdicts the in-process path
gives, in the candidates' order, and Ray is imported only when it is used."""

from __future__ import annotations

import subprocess
import sys

from tests.trainer.craft.test_validation import code_candidate
from trainer.lab.craft.candidates import write_family_candidates
from trainer.lab.craft.parallel import validate_many
from trainer.lab.craft.sandbox import Limits


def test_ray_and_in_process_give_identical_verdicts(tmp_path):
    # (a nondeterministic candidate is left out: its episodes, so its stats, differ run to run)
    folders = [code_candidate(tmp_path, n) for n in ("good", "instawin", "segfault",
                                                      "read_outside")]
    folders += write_family_candidates("maze", 2, tmp_path, seed=0)
    limits = Limits(stage_wall_s=10.0, cpu_s=20.0, memory_mb=256)
    local = validate_many(folders, limits=limits)
    ray = validate_many(folders, limits=limits, backend="ray", workers=2)
    assert (local.backend, ray.backend, ray.workers) == ("local", "ray", 2)
    assert [v.id for v in ray.verdicts] == [f.name for f in folders]
    assert ray.verdicts == local.verdicts
    assert [v.stage for v in local.verdicts[:4]] == ["accepted", "random_agent", "api", "api"]
    assert len(ray.cpu_s) == len(folders) and ray.setup_s > 0


def test_ray_is_not_imported_unless_used():
    code = ("import sys; import trainer.lab.craft.parallel, trainer.commands.craft; "
            "print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
