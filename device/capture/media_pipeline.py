"""The media-controller pipeline of a CSI-2 capture: bridge -> receiver -> video node, set up
with ``media-ctl`` (v4l-utils) before the video node can stream.

With a media-controller driver such as upstream ``bcm2835-unicam`` (Linux 6.11+), opening
``/dev/video0`` is not enough: the video node only streams when every subdevice pad on the
path from the HDMI-to-CSI-2 bridge (a TC358743) to it carries the format the node is set to,
and every link on that path is enabled. The upstream graph is

    "tc358743 10-000f" pad 0 (source) -> "unicam" pad 0 (sink)      bridge -> CSI-2 receiver
    "unicam" pad 1 (source)           -> "unicam-image" pad 0       receiver -> /dev/video0
    "unicam" pad 2 (source)           -> "unicam-embedded" pad 0    metadata -> /dev/video1

(the bridge's name is its driver, the I2C bus and its address, so it differs between boards;
older Raspberry Pi kernels link the bridge to "unicam-image" directly). `MediaPipeline`
reads the graph (``media-ctl -p``) rather than assuming names: the bridge is the entity whose
device node is ``[capture] control`` (its ``/dev/v4l-subdevN``), the video node the entity whose
device node is ``[capture] device``, and the path is followed along the links between them.
`MediaPipeline.configure` then enables each link on the path that is not enabled (``media-ctl
-l``) and sets every subdevice pad on it to the bus format at the DV timings' size (``media-ctl
-V``: the bridge's source pad, then each receiver's sink pad; a receiver copies its sink
format to its source pad). It is run after the DV timings are set on every open and after each
source change, as the size follows the host's mode.

The bus format is ``UYVY8_1X16`` by default: 16 bits a pixel on the CSI-2 lanes against
RGB888's 24, which is what lets the Zero 2 W's two lanes at 594 Mb/s carry 720p60 and 1080p30
at all (RGB888 needs 3 lanes for 720p60; :mod:`device.capture.csi_model` has tc358743's lane
rule). unicam writes it as ``V4L2_PIX_FMT_UYVY`` frames (BT.601 limited range from a TC358743),
which :mod:`device.capture.colour` converts to RGB (and the preprocess shader on the device).
``RGB888_1X24`` stays an option (``bus_format=``): unicam labels it ``RGB24`` but the bytes in
memory are B,G,R (:func:`device.capture.csi_model.rgb_channel_order`). The video node must be set
to the fourcc unicam pairs with the bus format (:attr:`MediaPipeline.pixel_format`), or STREAMON
fails with EPIPE.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import shutil
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from device.capture import csi_model

log = logging.getLogger(__name__)

#: The bus format set on the path by default: UYVY8_1X16, unicam's UYVY frames.
BUS_FORMAT = csi_model.BUS_FORMAT
#: The bus formats the TC358743 emits (tc358743_enum_mbus_code); RGB888_1X24 is the option.
BUS_FORMATS = csi_model.BRIDGE_BUS_FORMATS
BUS_FORMAT_NAME = re.compile(r"[A-Z0-9_]+")
MEDIA_CTL_PACKAGE = "v4l-utils"


class MediaPipelineError(OSError):
    """The media graph cannot be set up: no media-ctl, no graph holding the nodes, no path."""


@dataclass(frozen=True)
class Link:
    """One link of ``media-ctl -p``: from (entity, pad) to (entity, pad), with its flags."""

    source: str
    source_pad: int
    sink: str
    sink_pad: int
    flags: frozenset[str] = frozenset()

    @property
    def enabled(self) -> bool:
        return "ENABLED" in self.flags

    def spec(self, enable: bool = True) -> str:
        """The link as ``media-ctl -l`` takes it."""
        return f'"{self.source}":{self.source_pad} -> "{self.sink}":{self.sink_pad} ' \
               f'[{int(enable)}]'


@dataclass
class Entity:
    """One entity of the graph: name, type line, device node, pads (index -> SINK/SOURCE)."""

    id: int
    name: str
    type: str = ""
    node: str | None = None
    pads: dict[int, str] = field(default_factory=dict)

    @property
    def is_subdev(self) -> bool:
        return "subdev" in self.type


@dataclass
class Topology:
    """A media device's graph, as ``media-ctl -p`` prints it."""

    entities: dict[str, Entity]
    links: list[Link]

    def by_node(self, node: str) -> Entity | None:
        """The entity whose device node is `node` (symlinks such as /dev/pinfactory/capture
        resolved)."""
        want = os.path.realpath(node)
        for entity in self.entities.values():
            if entity.node is not None and os.path.realpath(entity.node) == want:
                return entity
        return None

    def path(self, start: str, end: str) -> list[Link]:
        """The links from entity `start` to entity `end`, following source pads to sinks."""
        frontier: list[tuple[str, list[Link]]] = [(start, [])]
        seen = {start}
        while frontier:
            name, route = frontier.pop(0)
            if name == end:
                return route
            for link in self.links:
                if link.source == name and link.sink not in seen:
                    seen.add(link.sink)
                    frontier.append((link.sink, [*route, link]))
        raise MediaPipelineError(f"media graph: no path of links from {start!r} to {end!r}")


ENTITY = re.compile(r"^- entity (\d+): (.+?) \(\d+ pads?, \d+ links?(?:, \d+ routes?)?\)\s*$")
PAD = re.compile(r"^\s+pad(\d+): (SINK|SOURCE)\b", re.IGNORECASE)  # "Sink" before v4l-utils 1.22
LINK = re.compile(r'^\s+(->|<-) "(.+)":(\d+) \[([A-Z_,]*)\]\s*$')


def parse_topology(text: str) -> Topology:
    """The entities, pads and links of ``media-ctl -p`` output."""
    entities: dict[str, Entity] = {}
    links: list[Link] = []
    entity: Entity | None = None
    pad: int | None = None
    for line in text.splitlines():
        if m := ENTITY.match(line):
            entity = Entity(int(m[1]), m[2])
            entities[entity.name] = entity
            pad = None
        elif entity is None:
            continue
        elif line.strip().startswith("type "):
            entity.type = line.strip()
        elif line.strip().startswith("device node name "):
            entity.node = line.strip().removeprefix("device node name ").strip()
        elif m := PAD.match(line):
            pad = int(m[1])
            entity.pads[pad] = m[2].upper()
        elif (m := LINK.match(line)) and pad is not None:
            flags = frozenset(f for f in m[4].split(",") if f)
            if m[1] == "->":  # each link is printed at both ends; keep the source end's copy
                links.append(Link(entity.name, pad, m[2], int(m[3]), flags))
    if not entities:
        raise MediaPipelineError("media-ctl -p printed no entities")
    return Topology(entities, links)


def run_media_ctl(argv: Sequence[str]) -> str:
    """Run ``media-ctl`` with `argv`; its stdout, or MediaPipelineError with its message."""
    binary = shutil.which("media-ctl")
    if binary is None:
        raise MediaPipelineError("the V4L2 source with [capture] control needs media-ctl "
                                 f"(apt-get install {MEDIA_CTL_PACKAGE})")
    done = subprocess.run([binary, *argv], capture_output=True, text=True, timeout=10)
    if done.returncode != 0:
        message = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no message"]
        raise MediaPipelineError(f"media-ctl {' '.join(argv)}: exit {done.returncode}: "
                                 f"{message[0]}")
    return done.stdout


class MediaPipeline:
    """Sets up the media graph from the bridge subdevice `control` to the video node `video`.

    `media_devices` are the /dev/mediaN nodes to look in (None: every one there is);
    `run` runs media-ctl with an argument list and returns its output (`run_media_ctl`).
    """

    def __init__(self, control: str, video: str, *, bus_format: str = BUS_FORMAT,
                 media_devices: Sequence[str] | None = None,
                 run: Callable[[Sequence[str]], str] = run_media_ctl) -> None:
        if not BUS_FORMAT_NAME.fullmatch(bus_format):
            raise ValueError(f"bus_format = {bus_format!r}: expected a media bus format name "
                             "such as RGB888_1X24")
        self.control = control
        self.video = video
        self.bus_format = bus_format
        self.media_devices = media_devices
        self.run = run
        self.media_device: str | None = None  # found on the first configure

    @property
    def pixel_format(self) -> str:
        """The V4L2 pixel format the video node must be set to for this bus format (unicam's
        pairing: UYVY8_1X16 -> UYVY, RGB888_1X24 -> RGB24); ValueError for a code unicam has
        no image format for."""
        return csi_model.fourcc_for(self.bus_format)

    def _find(self) -> tuple[str, Topology]:
        """The media device whose graph holds both nodes, and that graph."""
        candidates = (list(self.media_devices) if self.media_devices is not None
                      else sorted(glob.glob("/dev/media*")))
        if self.media_device is not None:  # the one found before, read again
            candidates = [self.media_device]
        for device in candidates:
            topology = parse_topology(self.run(["-d", device, "-p"]))
            if topology.by_node(self.control) and topology.by_node(self.video):
                return device, topology
        raise MediaPipelineError(f"no media device ({', '.join(candidates) or 'none found'}) "
                                 f"has both {self.control} and {self.video} in its graph")

    def commands(self, width: int, height: int) -> tuple[str, list[list[str]]]:
        """The media device, and the media-ctl argument lists that set up the path for a
        `width` x `height` frame: links to enable first, then the pad formats."""
        if not (1 <= width <= 8192 and 1 <= height <= 8192):
            raise ValueError(f"media pipeline size {width}x{height}: each side must be 1..8192")
        device, topology = self._find()
        bridge = topology.by_node(self.control)
        node = topology.by_node(self.video)
        assert bridge is not None and node is not None
        route = topology.path(bridge.name, node.name)
        argv: list[list[str]] = []
        for link in route:
            if not link.enabled:
                argv.append(["-d", device, "-l", link.spec()])
        fmt = f"[fmt:{self.bus_format}/{width}x{height} field:none]"
        pads = [f'"{route[0].source}":{route[0].source_pad} {fmt}']
        pads += [f'"{link.sink}":{link.sink_pad} {fmt}' for link in route
                 if topology.entities[link.sink].is_subdev]
        argv.append(["-d", device, "-V", ", ".join(pads)])
        return device, argv

    def configure(self, width: int, height: int) -> None:
        """Enable the path's links and set its pads to the bus format at `width` x `height`."""
        device, argv = self.commands(width, height)
        for args in argv:
            self.run(args)
        self.media_device = device
        log.info("media pipeline %s: %s -> %s at %s/%dx%d", device, self.control, self.video,
                 self.bus_format, width, height)
