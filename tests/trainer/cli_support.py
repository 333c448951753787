"""Running `pinfactory` in-process as the console script runs it, for the CLI tests."""

from __future__ import annotations

from device.command_line import main


def call_output(argv: list[str], capsys) -> tuple[int, str, str]:
    """``main(argv)``: its exit status, stdout and stderr (argparse's SystemExit included)."""
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        status = exc.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def call(argv: list[str], capsys) -> tuple[int, str]:
    """``main(argv)``: its exit status and stderr."""
    status, _, err = call_output(argv, capsys)
    return status, err


def one_line(err: str) -> str:
    """The single line of ``err``, asserting there is one and no traceback."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]
