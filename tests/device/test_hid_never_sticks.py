"""HID that never sticks, in one process: ErrorRollOver, keys checked at build time, absolute
clicks and drags, the LED OUT report read from a read-write node, one node per function."""

import os
import pty
import select
import tty

import numpy as np
import pytest

from device.config import load_device_config
from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.gadget import HidGadgetWriter, gadget_node, open_node
from device.hid.host import EmulatedHost
from device.hid.mapping import (
    KEY_A,
    KEY_UP,
    AbsolutePointerMapping,
    DiscreteKeyMapping,
    KeyChordMapping,
)
from device.hid.reports import ERROR_ROLLOVER, KeyboardLeds, KeyboardReport
from device.usb.identity import GadgetConfig


def test_seven_keys_send_error_rollover_and_the_host_keeps_its_keys():
    report = KeyboardReport(modifiers=0x02, keys=tuple(range(4, 11)))
    assert report.is_rollover and report.to_bytes() == bytes([0x02, 0] + [ERROR_ROLLOVER] * 6)
    host = EmulatedHost()
    host.apply(KeyboardReport(keys=(KEY_A,)))
    host.receive(KEYBOARD, report.to_bytes())
    assert host.keys == {KEY_A}
    with pytest.raises(ValueError, match=r"keys\[6\]=229 out of range"):
        KeyboardReport(keys=(4, 5, 6, 7, 8, 9, 0xE5))  # a bad key is named, rollover or not


@pytest.mark.parametrize("build, message", [
    (lambda: DiscreteKeyMapping(keys=(KEY_A, 0xE1)),
     r"^mapping 'keys': keys\[1\] = 0xE1 is a modifier usage \(0xE0\.\.0xE7\); key slots "
     r"take key usages 0x04\.\.0x65$"),
    (lambda: DiscreteKeyMapping(keys=(KEY_A, 0x05, KEY_A)),
     r"^mapping 'keys': keys\[2\] = 0x04 repeats keys\[0\]; each key may appear once$"),
    (lambda: DiscreteKeyMapping(keys=(0x70,)),
     r"^mapping 'keys': keys\[0\] = 0x70 is not a key usage \(0x04\.\.0x65\)$"),
    (lambda: KeyChordMapping(key_a=0xE0),
     r"^mapping 'chord': key_a = 0xE0 is a modifier usage"),
    (lambda: KeyChordMapping(key_b=KEY_A),
     r"^mapping 'chord': key_b = 0x04 repeats key_a"),
    (lambda: KeyChordMapping(key_a=KEY_UP),
     r"^mapping 'chord': key_a = 0x52 repeats arrow 1"),
    (lambda: AbsolutePointerMapping(button="hold"),
     r"^mapping 'absolute': button = 'hold': must be one of none, click, drag$"),
])
def test_bad_keys_are_refused_when_the_mapping_is_built(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def _play(mapping, actions):
    host = EmulatedHost(width=101, height=101)
    for action in actions:
        for report in mapping(np.asarray(action, np.float32)):
            host.receive(ABS_MOUSE, report.to_bytes())
    return host


def test_absolute_click_moves_presses_and_releases_at_the_point():
    host = _play(AbsolutePointerMapping(button="click"), [(0.0, 0.0, 1.0), (1.0, -1.0, -1.0)])
    assert host.clicks(1) == 1 and host.buttons == 0
    assert (host.x, host.y) == (100, 0)
    kinds = [e.kind for e in host.events]
    assert kinds == ["button_down", "button_up"]
    mapping = AbsolutePointerMapping(button="click")
    first = mapping(np.array([0.0, 0.0, 1.0]))
    assert [r.buttons for r in first] == [0, 1, 0]  # the host sees the move before the press
    assert len({(r.x, r.y) for r in first}) == 1


def test_absolute_drag_holds_the_button_across_steps():
    mapping = AbsolutePointerMapping(button="drag")
    host = _play(mapping, [(-1.0, -1.0, 1.0), (0.0, 0.0, 1.0)])
    assert host.buttons == 1 and (host.x, host.y) == (50, 50)
    host.receive(ABS_MOUSE, mapping(np.array([1.0, 1.0, -1.0]))[0].to_bytes())
    assert host.buttons == 0 and host.clicks(1) == 1
    with pytest.raises(ValueError, match=r"shape \(2,\), expected \(3,\)"):
        mapping([0.0, 0.0])


def test_keyboard_node_is_read_write_and_the_led_report_is_read_without_blocking():
    master, slave = pty.openpty()  # a character device standing in for /dev/hidg0
    tty.setraw(slave)
    try:
        writer = HidGadgetWriter(KEYBOARD, open_node(os.ttyname(slave), read=True))
        assert writer.open() and writer.leds is None  # nothing sent by the host yet
        writer.send(KeyboardReport(keys=(KEY_A,)))
        assert select.select([master], [], [], 1)[0]
        assert os.read(master, 8) == bytes([0, 0, KEY_A, 0, 0, 0, 0, 0])
        os.write(master, KeyboardLeds(caps_lock=True).to_bytes())
        select.select([slave], [], [], 1)
        assert writer.leds == KeyboardLeds(caps_lock=True)
        os.write(master, KeyboardLeds(num_lock=True, scroll_lock=True).to_bytes())
        select.select([slave], [], [], 1)
        assert writer.leds == KeyboardLeds(num_lock=True, scroll_lock=True)
        assert writer.leds == KeyboardLeds(num_lock=True, scroll_lock=True)  # kept, no block
        writer.close()
    finally:
        os.close(master)
        os.close(slave)


def test_a_fifo_node_stays_write_only_and_has_no_leds(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    try:
        writer = HidGadgetWriter(KEYBOARD, open_node(ep.path, read=True))
        writer.send(KeyboardReport(keys=(KEY_A,)))
        assert writer.leds is None and ep.poll() == 1 and host.keys == {KEY_A}
        writer.close()
        ep.poll()
        assert host.keys == frozenset()
    finally:
        ep.close()


def test_each_function_has_its_node_in_gadget_order():
    gadget = GadgetConfig(functions=("ncm", "abs-mouse", "keyboard"))
    assert gadget_node(gadget, ABS_MOUSE) == "/dev/hidg0"
    assert gadget_node(gadget, KEYBOARD) == "/dev/hidg1"
    with pytest.raises(ValueError, match=r"the rel-mouse function is not in \[gadget\] "
                                         r"functions \(ncm, abs-mouse, keyboard\)"):
        gadget_node(gadget, REL_MOUSE)


@pytest.mark.parametrize("text, node", [
    ('[actuator]\nmapping = "absolute"', "/dev/hidg1"),
    ('[actuator]\nmapping = "nudge"', "/dev/hidg2"),
    ('[actuator]\nmapping = "keys"', "/dev/hidg0"),
    ('[gadget]\nfunctions = ["abs-mouse", "keyboard"]\n[actuator]\nmapping = "chord"',
     "/dev/hidg1"),
    ('[actuator]\nmapping = "absolute"\nnode = "/tmp/abs"', "/tmp/abs"),
])
def test_the_config_picks_the_node_of_the_mappings_function(tmp_path, text, node):
    (tmp_path / "d.toml").write_text(text)
    assert load_device_config(tmp_path / "d.toml").hid_node() == node


def test_a_mapping_whose_function_the_gadget_lacks_is_refused_at_load(tmp_path):
    (tmp_path / "d.toml").write_text('[gadget]\nfunctions = ["keyboard", "ncm"]\n'
                                     '[actuator]\nmapping = "absolute"\n')
    with pytest.raises(ValueError, match=r"d\.toml: \[actuator\] mapping = 'absolute': the "
                                         r"abs-mouse function is not in \[gadget\] functions "
                                         r"\(keyboard, ncm\)$"):
        load_device_config(tmp_path / "d.toml")


def test_a_button_for_a_mapping_without_a_pointer_is_refused(tmp_path):
    (tmp_path / "d.toml").write_text('[actuator]\nmapping = "keys"\nbutton = "click"\n')
    with pytest.raises(ValueError, match=r"d\.toml: \[actuator\] button = 'click': only for "
                                         r"mapping = 'absolute' \(mapping is 'keys'\)$"):
        load_device_config(tmp_path / "d.toml")
    (tmp_path / "d.toml").write_text('[actuator]\nmapping = "absolute"\nbutton = "drag"\n')
    from device.actuate import open_sink

    sink = open_sink(load_device_config(tmp_path / "d.toml"))
    assert sink.mapping.button == "drag" and sink.writer.function == ABS_MOUSE
