"""The sandbox: a warmed fork server whose workers run under time and memory limits with an
audit hook that refuses network, process and filesystem access outside their folder."""

from __future__ import annotations

import pytest

from trainer.lab.craft.sandbox import Limits, Sandbox

ENTRIES = "tests.trainer.craft.sandbox_entries"


@pytest.fixture(scope="module")
def box():
    with Sandbox(("numpy",)) as b:
        yield b


def test_a_job_runs_in_its_folder_and_returns_its_result(box, tmp_path):
    out = box.run(tmp_path, f"{ENTRIES}:echo", ["a", "b"])
    assert out.failure is None
    assert out.result == {"folder": str(tmp_path), "cwd": str(tmp_path), "stages": ["a", "b"]}
    assert out.cpu_s >= 0 and out.wall_s > 0


def test_a_stage_past_its_wall_time_is_killed_and_named(box, tmp_path):
    out = box.run(tmp_path, f"{ENTRIES}:sleep_in_second_stage", [],
                  Limits(stage_wall_s=0.5))
    assert out.result is None
    assert (out.failure.kind, out.failure.stage) == ("timeout", "second")
    assert out.wall_s < 5
    # the server carries on with the next job
    assert box.run(tmp_path, f"{ENTRIES}:echo", []).failure is None


def test_the_cpu_limit_ends_a_spinning_worker(box, tmp_path):
    out = box.run(tmp_path, f"{ENTRIES}:spin", [], Limits(stage_wall_s=20, cpu_s=1))
    assert (out.failure.kind, out.failure.stage) == ("cpu", "spin")
    assert "CPU limit of 1 s" in out.failure.detail


def test_network_refused_even_through_a_module_imported_before(box, tmp_path):
    out = box.run(tmp_path, f"{ENTRIES}:connect", [])
    assert out.result == {"error": "sandbox refused network access (socket.__new__)"}


def test_reads_inside_the_folder_and_the_install_only_and_no_writes(box, tmp_path):
    (tmp_path / "data.txt").write_text("mine")
    r = box.run(tmp_path, f"{ENTRIES}:files", []).result
    assert r["own"] == "mine" and r["numpy"] is True
    assert r["outside"].endswith("for reading (outside the candidate's folder)")
    assert "for writing (no file may be written)" in r["write"]
    assert r["listdir"] == "sandbox refused listing '/' (outside the candidate's folder)"
    assert r["remove"].startswith("sandbox refused changing the filesystem (os.remove")
    assert r["fork"] == "sandbox refused starting or signalling a process (os.fork)"
    assert len(r["refusals"]) == 5
    assert (tmp_path / "data.txt").read_text() == "mine"
    assert not (tmp_path / "new.txt").exists()


def test_a_worker_that_exits_without_a_result(box, tmp_path):
    out = box.run(tmp_path, f"{ENTRIES}:exit_quietly", [])
    assert (out.failure.kind, out.failure.stage) == ("exit", "quit")
    assert out.failure.detail == "exited with status 0 without a result"


def test_the_worker_sees_no_secret_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("CRAFT_TEST_API_KEY", "sk-not-for-candidates")
    with Sandbox(()) as fresh:
        names = fresh.run(tmp_path, f"{ENTRIES}:environ", []).result
    assert "CRAFT_TEST_API_KEY" not in names and "PATH" in names


@pytest.mark.parametrize("kwargs, message", [
    ({"stage_wall_s": 0}, r"limits stage_wall_s = 0: must be a number of seconds in \(0, 3600\]"),
    ({"cpu_s": float("nan")}, r"limits cpu_s = nan"),
    ({"memory_mb": 10}, r"limits memory_mb = 10: must be an integer 64..1048576"),
])
def test_limits_name_the_field_value_and_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Limits(**kwargs)
