"""Moved: the `pinfactory` command line is `device.command_line` (issue 28).

Kept so that console scripts installed before the move (``from trainer.cli import main``) and
``python -m trainer.cli`` keep working; new code imports `device.command_line`.
pinfactory-move: keep
"""

import sys

from device.command_line import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
