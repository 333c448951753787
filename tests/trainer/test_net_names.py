"""One list of regimes, presets and modes, read by training, presets, report and the CLI."""

from __future__ import annotations

import subprocess
import sys

import pytest

from trainer.commands import calf as calf_command
from trainer.lab.calf import modes
from trainer.lab.calf.calf_training import training_edges
from trainer.library.net import LINK_PRESETS, REGIME_LINKS, preset, regime
from trainer.library.net.names import PRESETS, REGIMES


def test_every_list_is_the_one_list() -> None:
    assert tuple(REGIME_LINKS) == REGIMES and tuple(LINK_PRESETS) == PRESETS
    assert calf_command._REGIMES is REGIMES and calf_command._MODES is modes.MODES
    assert tuple(modes.MODE_LABELS) == modes.MODES
    assert set(modes.SIM_MODES.values()) <= set(PRESETS) | set(REGIMES)
    assert set(modes.RT_MODES.values()) <= set(PRESETS)
    for name in REGIMES:
        assert training_edges(name, 1)


def test_unknown_names_are_refused_with_the_known_ones_listed() -> None:
    with pytest.raises(ValueError, match="unknown regime 'nope'; known: baseline, delay-only"):
        regime("nope")
    with pytest.raises(ValueError, match="regime='combined' is not one of baseline"):
        training_edges("combined", 1)
    assert regime("combined") == regime("full")  # the thesis's other name for it
    assert preset("Wi-Fi_degraded") == LINK_PRESETS["wifi-degraded"]


def test_the_name_lists_import_without_numpy() -> None:
    code = ("import sys, trainer.library.net.names, trainer.lab.calf.modes; "
            "print('numpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
