"""Sinks and sources as plug-ins: each picked by name from its registry, behind one interface."""

import asyncio
import uuid

import can
import numpy as np
import pytest
from PIL import Image

from device import actuate
from device.actuate import ActionSink, CallbackSink, HidActionSink, LogSink, as_sink, open_sink
from device.can_sink import CanActionSink
from device.capture import source as capture
from device.capture.files import ImageFileSource
from device.config import DeviceConfig, load_device_config
from device.hid.descriptors import KEYBOARD
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.host import EmulatedHost
from device.hid.mapping import KEY_A, KEY_B, KEY_UP
from device.run_command import crop_rule, open_source
from shaders.preprocess import CropWindow


def _cfg(tmp_path, text):
    (tmp_path / "d.toml").write_text(text)
    return load_device_config(tmp_path / "d.toml")


def test_every_run_loop_sink_is_an_action_sink(tmp_path):
    assert set(actuate.SINKS) == {"hid", "can", "log"}
    assert isinstance(open_sink(_cfg(tmp_path, '[actuator]\ntype = "log"')), LogSink)
    seen = []
    wrapped = as_sink(seen.append)
    assert isinstance(wrapped, CallbackSink) and as_sink(wrapped) is wrapped
    wrapped.send(3)
    wrapped.release_all()
    wrapped.close()
    assert seen == [3]


def test_the_hid_sink_sends_through_the_mapping_and_releases_all(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    try:
        sink = open_sink(_cfg(tmp_path, f'[actuator]\nmapping = "chord"\nnode = "{ep.path}"'))
        assert isinstance(sink, HidActionSink) and isinstance(sink, ActionSink)
        sink.send(np.array([1, 1, 1]))
        ep.poll()
        assert host.keys == {KEY_UP, KEY_A, KEY_B}
        sink.release_all()
        sink.release_all()  # nothing held: nothing more written
        ep.poll()
        assert host.keys == frozenset() and len(ep.raw) == 2
        sink.close()
        assert sink.counters() == {"SENT": 2}
    finally:
        ep.close()


def test_the_can_sink_is_picked_by_type_and_releases_to_the_safe_frame(tmp_path):
    channel = f"pf-plugin-{uuid.uuid4().hex}"
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        cfg = _cfg(tmp_path, f"""
[actuator]
type = "can"
[can]
interface = "virtual"
channel = "{channel}"
[[can.frames]]
name = "drive"
arbitration_id = 0x42
length = 1
safe = {{ speed = 0 }}
[[can.frames.signals]]
name = "speed"
action = 0
format = "b"
""")
        sink = open_sink(cfg)
        assert isinstance(sink, CanActionSink)
        sink.send(np.array([7.0]))
        sink.release_all()
        sink.close()
        frames = [bytes(peer.recv(timeout=1).data) for _ in range(3)]
        assert frames == [b"\x07", b"\x00", b"\x00"]
        assert sink.counters()["sent"] == 1 and sink.counters()["safe_sent"] == 1
    finally:
        peer.shutdown()


def test_a_registered_sink_plug_in_is_opened_by_its_name(monkeypatch):
    monkeypatch.setattr(actuate, "SINKS", dict(actuate.SINKS))
    actuate.register_sink("log", "tests.device.test_plugins:_custom_sink")
    cfg = DeviceConfig()
    cfg.actuator.type = "log"
    assert open_sink(cfg) == "custom log"
    cfg.actuator.type = "serial"
    with pytest.raises(ValueError, match=r"\[actuator\] type = 'serial': must be one of hid, "
                                         r"can, log$"):
        open_sink(cfg)


def _custom_sink(cfg):
    return f"custom {cfg.actuator.type}"


def test_sources_are_picked_by_name_and_images_is_the_old_name_of_files(tmp_path):
    assert set(capture.SOURCES) == {"emulated", "v4l2", "x11", "files"}
    Image.new("RGB", (12, 10), (1, 2, 3)).save(tmp_path / "a.png")
    for name in ("files", "images"):
        cfg = _cfg(tmp_path, f'[capture]\ntype = "{name}"\npaths = ["{tmp_path / "a.png"}"]')
        src = open_source(cfg)
        assert isinstance(src, ImageFileSource) and src.mode.width == 12
    emulated = open_source(_cfg(tmp_path, '[capture]\ntype = "emulated"\nmode = "40x30@120"'))
    frame = asyncio.run(emulated.next_frame())
    assert frame.pixels.shape[:2] == (30, 40) and emulated.mode.refresh_hz == 120
    with pytest.raises(ValueError, match=r"\[capture\] type = 'files' needs paths = \[\.\.\.\]"):
        open_source(_cfg(tmp_path, '[capture]\ntype = "files"'))


def test_a_registered_source_plug_in_is_opened_by_its_name(monkeypatch):
    monkeypatch.setattr(capture, "SOURCES", dict(capture.SOURCES))
    capture.register_source("x11", "device.capture.emulated:open_emulated")
    cfg = DeviceConfig()
    cfg.capture.type = "x11"
    assert open_source(cfg).mode.width == 640
    cfg.capture.type = "vnc"
    with pytest.raises(ValueError, match=r"type = 'vnc': must be one of emulated, v4l2"):
        open_source(cfg)


def test_the_crop_follows_the_frame_size(tmp_path):
    rule = crop_rule(_cfg(tmp_path, "[capture]\ncrop = [10, 10, 100, 50]"))
    assert rule(480, 640) == CropWindow(10, 10, 100, 50)
    assert rule(40, 60) is None  # a mode too small for the window: the whole frame
    assert crop_rule(DeviceConfig())(480, 640) is None


def test_the_schema_offers_exactly_the_registered_plug_ins():
    from device.config import ActuatorSection, CaptureSection
    from device.schema import table_of

    kinds = table_of(ActuatorSection).key("type").kind.choices
    sources = table_of(CaptureSection).key("type").kind.choices
    assert set(kinds) == set(actuate.SINKS)
    assert set(sources) == set(capture.SOURCES) | set(capture.SOURCE_ALIASES)
