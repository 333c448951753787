"""The `pinfactory` command starts on an edge image that has no trainer/ (issue 28).

The command line lives in device/ (``device.command_line``); a subcommand whose part is not
installed stays listed and answers, in one line, that its part is missing.
"""

import subprocess
import sys
import textwrap

PROGRAM = textwrap.dedent("""
    import sys
    class Absent:
        def find_spec(self, name, path=None, target=None):
            top = name.partition(".")[0]
            if top in {"trainer", "torch", "gymnasium", "stable_baselines3"}:
                raise ModuleNotFoundError(f"No module named {top!r}", name=top)
    sys.meta_path.insert(0, Absent())
    from device.command_line import main
    sys.exit(main(sys.argv[1:]))
""")


def _pinfactory(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PROGRAM, *argv], capture_output=True,
                          text=True, timeout=120)


def test_the_device_subcommands_run_without_trainer() -> None:
    for argv in (["--help"], ["device", "--help"], ["firmware", "--help"]):
        out = _pinfactory(*argv)
        assert out.returncode == 0, out.stderr
        assert "usage: pinfactory" in out.stdout


def test_a_trainer_subcommand_says_in_one_line_that_trainer_is_missing() -> None:
    out = _pinfactory("train", "--task", "cartpole")
    assert out.returncode == 2
    assert out.stderr.splitlines() == [
        "pinfactory train: error: needs the trainer/ part, which is not installed here"]
