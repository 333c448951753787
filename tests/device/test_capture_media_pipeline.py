"""The media-controller pipeline of a TC358743 on upstream bcm2835-unicam: the graph read from
`media-ctl -p` (a hand-written fixture, tests/device/data/), the media-ctl commands built from
it, and the V4L2 source running them after the DV timings are set and after a source change."""

import asyncio
from pathlib import Path

import pytest

from device.capture.media_pipeline import (
    MediaPipeline,
    MediaPipelineError,
    parse_topology,
    run_media_ctl,
)
from device.capture.source import NoSignal
from device.capture.timing import SRC_CH_RESOLUTION
from device.capture.v4l2 import V4L2Source
from tests.device.test_capture_v4l2 import FMT, T8X6, T12X4, FakeNode, Opener, fmt_of, frame

UNICAM = (Path(__file__).parent / "data/media_ctl_unicam_tc358743.txt").read_text()

#: Another media device on the same board (the ISP's codec), which holds neither node.
CODEC = """\
Device topology
- entity 1: bcm2835-codec-decode-source (0 pad, 0 link)
            type Node subtype V4L flags 0
            device node name /dev/video10
"""

#: An older kernel's graph: the bridge linked to the video node directly, the link disabled.
DIRECT = """\
Device topology
- entity 1: tc358743 0-000f (1 pad, 1 link)
            type V4L2 subdev subtype Unknown flags 0
            device node name /dev/v4l-subdev0
	pad0: Source
		[fmt:UYVY8_2X8/1280x720 field:none]
		-> "unicam-image":0 []

- entity 3: unicam-image (1 pad, 1 link)
            type Node subtype V4L flags 1
            device node name /dev/video0
	pad0: Sink
		<- "tc358743 0-000f":0 []
"""


class MediaCtl:
    """media-ctl as the graphs `graphs` (/dev/mediaN -> `-p` output) print themselves;
    records every argument list it is given."""

    def __init__(self, graphs):
        self.graphs, self.calls = graphs, []

    def __call__(self, argv):
        argv = list(argv)
        self.calls.append(argv)
        return self.graphs[argv[1]] if argv[2] == "-p" else ""


def test_the_fixture_parses_into_unicam_and_the_bridge_with_their_links():
    topology = parse_topology(UNICAM)
    assert set(topology.entities) == {"unicam", "tc358743 10-000f", "unicam-image",
                                      "unicam-embedded"}
    bridge = topology.by_node("/dev/v4l-subdev1")
    assert bridge.name == "tc358743 10-000f" and bridge.pads == {0: "SOURCE"}
    assert bridge.is_subdev and not topology.by_node("/dev/video0").is_subdev
    assert topology.entities["unicam"].pads == {0: "SINK", 1: "SOURCE", 2: "SOURCE"}
    assert [(ln.source, ln.source_pad, ln.sink, ln.sink_pad) for ln in topology.links] == [
        ("unicam", 1, "unicam-image", 0), ("unicam", 2, "unicam-embedded", 0),
        ("tc358743 10-000f", 0, "unicam", 0)]
    assert all(ln.enabled and "IMMUTABLE" in ln.flags for ln in topology.links)
    route = topology.path("tc358743 10-000f", "unicam-image")
    assert [(ln.source, ln.sink) for ln in route] == [("tc358743 10-000f", "unicam"),
                                                      ("unicam", "unicam-image")]


def test_the_pads_from_the_bridge_to_unicam_get_the_bus_format_at_the_timings_size():
    media_ctl = MediaCtl({"/dev/media0": CODEC, "/dev/media1": UNICAM})
    pipeline = MediaPipeline("/dev/v4l-subdev1", "/dev/video0",
                             media_devices=["/dev/media0", "/dev/media1"], run=media_ctl)
    assert pipeline.bus_format == "UYVY8_1X16" and pipeline.pixel_format == "UYVY"
    pipeline.configure(1920, 1080)
    fmt = "[fmt:UYVY8_1X16/1920x1080 field:none]"
    assert media_ctl.calls == [
        ["-d", "/dev/media0", "-p"], ["-d", "/dev/media1", "-p"],  # the graph with both nodes
        # immutable links are already enabled: only the formats, bridge source then unicam sink
        ["-d", "/dev/media1", "-V", f'"tc358743 10-000f":0 {fmt}, "unicam":0 {fmt}']]
    assert pipeline.media_device == "/dev/media1"
    media_ctl.calls.clear()
    pipeline.configure(1280, 720)  # after a source change: the same device, read again
    assert media_ctl.calls[0] == ["-d", "/dev/media1", "-p"]
    assert media_ctl.calls[1][3] == ('"tc358743 10-000f":0 [fmt:UYVY8_1X16/1280x720 '
                                     'field:none], "unicam":0 [fmt:UYVY8_1X16/1280x720 '
                                     'field:none]')


def test_rgb888_stays_an_option_with_the_fourcc_unicam_pairs_with_it():
    media_ctl = MediaCtl({"/dev/media0": UNICAM})
    pipeline = MediaPipeline("/dev/v4l-subdev1", "/dev/video0", bus_format="RGB888_1X24",
                             media_devices=["/dev/media0"], run=media_ctl)
    assert pipeline.pixel_format == "RGB24"  # unicam's label; the bytes are B,G,R
    _, argv = pipeline.commands(1280, 720)
    assert argv[-1][3] == ('"tc358743 10-000f":0 [fmt:RGB888_1X24/1280x720 field:none], '
                           '"unicam":0 [fmt:RGB888_1X24/1280x720 field:none]')
    with pytest.raises(ValueError, match="bus format UYVY8_2X8: not in unicam's image formats"):
        _ = MediaPipeline("/dev/v4l-subdev1", "/dev/video0", bus_format="UYVY8_2X8").pixel_format


def test_a_disabled_link_is_enabled_before_the_formats_are_set():
    media_ctl = MediaCtl({"/dev/media0": DIRECT})
    pipeline = MediaPipeline("/dev/v4l-subdev0", "/dev/video0", bus_format="UYVY8_1X16",
                             media_devices=["/dev/media0"], run=media_ctl)
    _, argv = pipeline.commands(1280, 720)
    assert argv == [["-d", "/dev/media0", "-l", '"tc358743 0-000f":0 -> "unicam-image":0 [1]'],
                    ["-d", "/dev/media0", "-V",
                     '"tc358743 0-000f":0 [fmt:UYVY8_1X16/1280x720 field:none]']]


def test_missing_media_ctl_nodes_or_paths_are_one_clear_line(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no media-ctl on it
    with pytest.raises(MediaPipelineError, match=r"needs media-ctl \(apt-get install "
                                                 r"v4l-utils\)"):
        run_media_ctl(["-p"])
    pipeline = MediaPipeline("/dev/v4l-subdev7", "/dev/video0", media_devices=["/dev/media1"],
                             run=MediaCtl({"/dev/media1": UNICAM}))
    with pytest.raises(MediaPipelineError, match=r"no media device \(/dev/media1\) has both "
                                                 r"/dev/v4l-subdev7 and /dev/video0"):
        pipeline.configure(1920, 1080)
    backwards = MediaPipeline("/dev/video0", "/dev/v4l-subdev1", media_devices=["/dev/media1"],
                              run=MediaCtl({"/dev/media1": UNICAM}))
    with pytest.raises(MediaPipelineError, match="no path of links from 'unicam-image' to "
                                                 "'tc358743 10-000f'"):
        backwards.configure(1920, 1080)
    with pytest.raises(ValueError, match="bus_format = 'rgb': expected a media bus format"):
        MediaPipeline("/dev/v4l-subdev1", "/dev/video0", bus_format="rgb")


def test_the_v4l2_source_sets_up_the_pipeline_after_the_timings_and_after_a_source_change():
    node = FakeNode(FMT, [frame(0, 1, fmt_of(T8X6)), frame(1, 2, fmt_of(T12X4))],
                    timings=[T8X6, T12X4], events={1: SRC_CH_RESOLUTION})
    media_ctl = MediaCtl({"/dev/media0": UNICAM})

    class Recorded(MediaPipeline):
        def configure(self, width, height):
            node.calls.append(("media-ctl", width, height))
            super().configure(width, height)

    # the V4L2 source still reads RGB24 frames: the pads get the matching RGB888 code
    pipeline = Recorded("/dev/v4l-subdev1", "/dev/video0", bus_format="RGB888_1X24",
                        media_devices=["/dev/media0"], run=media_ctl)
    src = V4L2Source("/dev/video0", opener=Opener(node), pipeline=pipeline)
    assert asyncio.run(src.next_frame()).pixels.shape == (6, 8, 3)
    assert asyncio.run(src.next_frame()).pixels.shape == (4, 12, 3)
    calls = [c for c in node.calls if c != "SUBSCRIBE_EVENT" and c[0] != "S_EDID"]
    assert calls == ["open", "QUERY_DV_TIMINGS", ("S_DV_TIMINGS", 8, 6), ("media-ctl", 8, 6),
                     ("configure", (8, 6)), "stop", "QUERY_DV_TIMINGS", ("S_DV_TIMINGS", 12, 4),
                     ("media-ctl", 12, 4), ("configure", (12, 4))]
    assert [c[3] for c in media_ctl.calls if c[2] == "-V"] == [
        '"tc358743 10-000f":0 [fmt:RGB888_1X24/8x6 field:none], '
        '"unicam":0 [fmt:RGB888_1X24/8x6 field:none]',
        '"tc358743 10-000f":0 [fmt:RGB888_1X24/12x4 field:none], '
        '"unicam":0 [fmt:RGB888_1X24/12x4 field:none]']


def test_a_failing_media_ctl_on_a_source_change_is_no_signal_and_a_reopen():
    first = FakeNode(FMT, [frame(0, 1, fmt_of(T8X6))], timings=[T8X6, T12X4],
                     events={1: SRC_CH_RESOLUTION})
    second = FakeNode(FMT, [frame(0, 2, fmt_of(T12X4))], timings=[T12X4])
    fail = {"on": False}

    def media_ctl(argv):
        if argv[2] == "-V" and fail["on"]:
            raise MediaPipelineError("media-ctl -V: exit 1: Unable to set format: Device or "
                                     "resource busy (-16)")
        return UNICAM if argv[2] == "-p" else ""

    pipeline = MediaPipeline("/dev/v4l-subdev1", "/dev/video0", media_devices=["/dev/media0"],
                             run=media_ctl)
    src = V4L2Source("/dev/video0", opener=Opener(first, second), pipeline=pipeline,
                     backoff=(0.01, 0.05))
    asyncio.run(src.next_frame())
    fail["on"] = True
    with pytest.raises(NoSignal, match=r"Unable to set format.*; reopening in 0.01 s"):
        asyncio.run(src.next_frame())
    assert first.closed == 1 and src.stats.errors == 1
    fail["on"] = False
    assert asyncio.run(src.next_frame()).pixels.shape == (4, 12, 3)


def test_the_image_installs_the_package_that_has_media_ctl():
    from device.capture.media_pipeline import MEDIA_CTL_PACKAGE
    from firmware.image import PACKAGES

    assert MEDIA_CTL_PACKAGE == "v4l-utils" and MEDIA_CTL_PACKAGE in PACKAGES


def test_an_unset_control_takes_the_images_udev_link_when_it_exists(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from device.capture import v4l2

    section = SimpleNamespace(device=str(tmp_path / "video0"), control=None, mode=None)
    monkeypatch.setattr(v4l2, "IMAGE_CONTROL_LINK", str(tmp_path / "capture-control"))
    # only what from_config chooses, without opening a node
    monkeypatch.setattr(V4L2Source, "__init__",
                        lambda self, path, mode=None, opener=None, pipeline=None, **_:
                        setattr(self, "pipeline", pipeline))
    assert V4L2Source.from_config(section).pipeline is None  # no link: the capture node
    (tmp_path / "capture-control").touch()
    pipeline = V4L2Source.from_config(section).pipeline
    assert pipeline is not None and pipeline.control == str(tmp_path / "capture-control")
