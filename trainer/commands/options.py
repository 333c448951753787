"""The argparse types every subcommand shares (``port_number``, ``positive_int``, ...) and the
no-overwrite-without-``--force`` rules.

They are defined once in ``device.options`` (``device`` may not import ``trainer``, and the
device commands use them too) and re-exported here for the trainer's commands.
"""

from __future__ import annotations

from device.options import (
    MAX_PORT,
    host_port,
    int_range,
    non_negative_float,
    non_negative_int,
    port_number,
    positive_int,
    refuse_earlier_output,
    refuse_overwrite,
)

__all__ = ["MAX_PORT", "host_port", "int_range", "non_negative_float", "non_negative_int",
           "port_number", "positive_int", "refuse_earlier_output", "refuse_overwrite"]
