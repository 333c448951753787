"""MiniGrid as the emulated host: its screen is the pixel policy's 84x84 view at 4x inside a
window frame, and its input the seven key presses the device's HID keyboard sends."""

from __future__ import annotations

import numpy as np
import pytest

from device.hid.descriptors import KEYBOARD
from device.hid.mapping import DiscreteKeyMapping
from device.hid.reports import KeyboardReport
from trainer.hosts.emulation.gym_host import (
    BORDER,
    BORDER_COLOUR,
    MINIGRID_KEYS,
    TITLE_BAR,
    TITLE_COLOUR,
    minigrid_host,
)
from trainer.library.pixel_envs import make_pixel_env


@pytest.fixture
def host(tmp_path):
    h = minigrid_host(tmp_path / "hidg0", "minigrid-doorkey", seed=7, reseed=True)
    h.endpoint.poll = lambda: 0  # the reports arrive below, decoded
    yield h
    h.close()


def _press(host, action: int) -> int:
    for report in DiscreteKeyMapping(keys=MINIGRID_KEYS)(action):
        host.hid.receive(KEYBOARD, report.to_bytes())
    return host.pump()


def test_the_screen_is_the_policys_view_at_4x_in_a_window_frame(host):
    screen = host.render()
    assert screen.shape == (TITLE_BAR + 336 + BORDER, 336 + 2 * BORDER, 3)
    ref = make_pixel_env("minigrid-doorkey", frame_stack=1)
    view = np.asarray(ref.reset(seed=7)[0])
    x, y, w, h = host.env.view_box
    np.testing.assert_array_equal(screen[y:y + h:4, x:x + w:4], view)  # each pixel a 4x4 square
    np.testing.assert_array_equal(screen[y + 3:y + h:4, x + 3:x + w:4], view)
    assert (screen[:TITLE_BAR] == TITLE_COLOUR).all()
    below_title = screen[TITLE_BAR:]
    assert (below_title[-BORDER:] == BORDER_COLOUR).all()
    assert (below_title[:, :BORDER] == BORDER_COLOUR).all()
    assert (below_title[:, -BORDER:] == BORDER_COLOUR).all()


def test_key_presses_are_minigrids_actions_and_episodes_are_seeded(host):
    ref = make_pixel_env("minigrid-doorkey", frame_stack=1)
    ref.reset(seed=7)
    for action in (1, 2, 2, 0, 5):  # right, forward, forward, left, toggle
        assert _press(host, action) == 1
        expected = np.asarray(ref.step(action)[0])
        x, y, w, h = host.env.view_box
        np.testing.assert_array_equal(host.render()[y:y + h:4, x:x + w:4], expected)
    host.hid.receive(KEYBOARD, KeyboardReport(keys=(0x04,)).to_bytes())  # an unmapped key
    assert host.pump() == 0 and host.steps == 5
    while not host.returns:  # "done" ends nothing in DoorKey; the time limit does
        _press(host, 6)
    # the second episode starts on seed 8, as `pinfactory eval` numbers them
    view = np.asarray(ref.reset(seed=8)[0])
    x, y, w, h = host.env.view_box
    np.testing.assert_array_equal(host.render()[y:y + h:4, x:x + w:4], view)


def test_only_minigrid_tasks_make_a_minigrid_host(tmp_path):
    with pytest.raises(ValueError, match="task 'cartpole' is not a MiniGrid pixel task"):
        minigrid_host(tmp_path / "hidg0", "cartpole")
