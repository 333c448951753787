"""SB3 models that write logs only where they were asked to.

Without a TensorBoard folder, SB3's ``learn()`` configures its logger with no folder, and
``stable_baselines3.common.logger.configure`` then creates a fresh ``SB3-<timestamp>`` folder
under the system's temporary directory on every call, which nothing reads or removes. A model
given its own logger keeps it across ``learn()`` calls, so a run without TensorBoard writes
nothing outside its run directory.
"""

from __future__ import annotations

import sys
from typing import Any


def without_stray_logs(model: Any) -> Any:
    """Give ``model`` a folder-less logger (console output at ``verbose >= 1``) unless it logs
    to TensorBoard; the same model back."""
    if getattr(model, "tensorboard_log", None) is not None:
        return model
    from stable_baselines3.common.logger import HumanOutputFormat, Logger

    formats = [HumanOutputFormat(sys.stdout)] if getattr(model, "verbose", 0) >= 1 else []
    model.set_logger(Logger(folder=None, output_formats=formats))
    return model


__all__ = ["without_stray_logs"]
