"""A model of the CSI-2 path the Zero 2 W captures through: TC358743 -> bcm2835-unicam.

vivid (the kernel's virtual HDMI input, which the kernel tests run against) has no CSI-2 lanes,
so the rules that decide whether a host's mode reaches memory at all are encoded here, each with
the driver function it comes from, and the tests check the model against the driver's numbers.
Sources read: ``drivers/media/i2c/tc358743.c`` and
``drivers/media/platform/broadcom/bcm2835-unicam.c`` of Linux 6.12 (Debian 13's kernel; the
same rules hold in 6.1's downstream ``drivers/media/platform/bcm2835/bcm2835-unicam.c``
except where noted), and ``include/uapi/linux/videodev2.h``.

The rules:

1. **Lanes needed** (tc358743.c, ``tc358743_num_csi_lanes_needed``): the bridge sends only the
   active pixels, ``bps = width * height * fps * bits_per_pixel`` with 16 bits for
   ``MEDIA_BUS_FMT_UYVY8_1X16`` and 24 for anything else (RGB888_1X24), where ``fps`` is the
   driver's integer ``fps()`` (pixel clock over total pixels per frame, DIV_ROUND_CLOSEST, so
   59.94 Hz counts as 60). The lane rate is the PLL's, ``bps_pr_lane = (refclk_hz / pll_prd) *
   pll_fbd``; the lanes needed are ``DIV_ROUND_UP(bps, bps_pr_lane)``. ``tc358743_set_csi``
   then drives that many lanes and ``tc358743_get_mbus_config`` reports it to the receiver
   (more than 4: -EINVAL).
2. **The PLL** (tc358743.c, ``tc358743_probe_of``): ``pll_prd = refclk_hz / 6000000`` (refclk
   26, 27 or 42 MHz only), ``bps_pr_lane = 2 * link-frequencies[0]`` must lie in 62.5 Mb/s ..
   1 Gb/s (else probe fails, "unsupported bps per lane"), ``pll_fbd = bps_pr_lane / refclk_hz *
   pll_prd`` in C's integer arithmetic, left to right.
3. **D-PHY timings** (tc358743.c, ``tc358743_probe_of``): the LINEINITCNT, TCLK_*, THS_* ...
   constants are copied from Toshiba's spreadsheet for **594 Mb/s per lane only** (297 MHz link
   frequency); any other rate logs "untested bps per lane" and runs with the 594 Mb/s
   constants. Raspberry Pi's downstream kernel carries "media: tc358743: Add support for
   972Mbit/s link freq." (Dave Stevenson, 2018), which adds a 972 Mb/s (486 MHz) table; Debian's
   6.12 does not.
4. **Bus formats** (tc358743.c, ``tc358743_enum_mbus_code`` / ``tc358743_set_fmt``): the bridge
   emits ``RGB888_1X24`` or ``UYVY8_1X16`` and ignores any other code. For UYVY it selects
   BT.601 limited range (``tc358743_set_csi_color_space``: ``MASK_VOUT_COLOR_601_YCBCR_LIMITED``,
   4:2:2 with the 100% filter ``MASK_VOUT_422FIL_100``) and reports colorspace SMPTE170M
   (``tc358743_g_colorspace``); RGB888 is full range and reports SRGB.
5. **Receiver lanes** (bcm2835-unicam.c, ``unicam_num_data_lanes``, called from
   ``unicam_start_streaming``): the lanes the bridge reports must be 1, 2 or 4 ("has requested
   %u data lanes, invalid") and no more than the DT's ``data-lanes`` ("has requested %u data
   lanes, >%u configured in DT"); either fails STREAMON with -EINVAL.
6. **Receiver formats** (bcm2835-unicam.c, ``unicam_image_formats``): each media bus code maps
   to one V4L2 fourcc; ``unicam_video_link_validate`` fails STREAMON with -EPIPE unless the
   video node's fourcc is the one mapped to the pad's code and the sizes match.
7. **Byte order of RGB888** (raspberrypi/linux issue #6068, "TC358743 produces BGR instead of
   RGB"): unicam maps ``RGB888_1X24`` to ``V4L2_PIX_FMT_RGB24`` but writes the CSI-2 RGB888
   bytes as they arrive, blue first: memory holds B,G,R. ustreamer swaps them
   (``--format-swap-rgb``); the upstream fix ("media: bcm2835-unicam: Fix RGB format / mbus code
   association", Maxime Ripard, v5 Feb 2026) relabels that code as ``BGR24``. Either way the
   bytes from a TC358743 are B,G,R.
8. **Line stride** (bcm2835-unicam.c, ``unicam_calc_image_size_bpl``): the width is aligned to
   the nearest 4 pixels (``v4l_bound_align_image`` with walign 2) and each line to
   ``UNICAM_IMAGE_BPL_ALIGNMENT`` (32 bytes).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

log = logging.getLogger(__name__)

#: The Zero 2 W's camera connector: two CSI-2 data lanes to unicam1.
ZERO2W_LANES = 2
#: The bridge board's reference clock (the overlay's fixed clock).
REFCLK_HZ = 27_000_000
#: tc358743_probe_of: the reference clocks tc358743_set_ref_clk accepts.
REFCLKS_HZ = (26_000_000, 27_000_000, 42_000_000)
#: tc358743_probe_of: "The CSI bps per lane must be between 62.5 Mbps and 1 Gbps."
MIN_BPS_PER_LANE, MAX_BPS_PER_LANE = 62_500_000, 1_000_000_000

#: tc358743_probe_of in mainline (6.1, 6.12): D-PHY timings exist for this lane rate only.
TIMED_BPS_PER_LANE_MAINLINE = frozenset({594_000_000})
#: With the downstream patch "media: tc358743: Add support for 972Mbit/s link freq.".
TIMED_BPS_PER_LANE_DOWNSTREAM = frozenset({594_000_000, 972_000_000})
#: The link frequencies (Hz, half the lane bit rate: DDR) the shipped driver has timings for.
SUPPORTED_LINK_FREQUENCIES = tuple(sorted(b // 2 for b in TIMED_BPS_PER_LANE_MAINLINE))
#: The link frequency the device's overlay asks for: 297 MHz = 594 Mb/s per lane.
LINK_FREQUENCY_HZ = 297_000_000

#: tc358743_enum_mbus_code / tc358743_set_fmt: the codes the bridge emits.
BRIDGE_BUS_FORMATS = ("RGB888_1X24", "UYVY8_1X16")
#: The bus format the device captures in: half RGB888's bandwidth per pixel (16 vs 24 bits).
BUS_FORMAT = "UYVY8_1X16"

#: unicam_num_data_lanes: the lane counts the receiver will run.
UNICAM_LANE_COUNTS = (1, 2, 4)
#: unicam's driver name (UNICAM_MODULE_NAME), as VIDIOC_QUERYCAP reports it.
UNICAM_DRIVER = "unicam"
UNICAM_IMAGE_BPL_ALIGNMENT = 32
UNICAM_WIDTH_ALIGNMENT = 4


@dataclass(frozen=True)
class UnicamFormat:
    """One row of unicam_image_formats (the YUV and RGB rows; Bayer and grey are not used)."""

    code: str  # media bus code, without MEDIA_BUS_FMT_
    fourcc: str  # the V4L2 pixel format's name, without V4L2_PIX_FMT_
    depth: int  # bits per pixel in memory
    memory_order: str  # the byte order in memory for one pixel (or one 2-pixel group)


#: unicam_image_formats (6.12), with the byte order a TC358743 really lands in memory.
UNICAM_FORMATS: dict[str, UnicamFormat] = {f.code: f for f in (
    UnicamFormat("YUYV8_1X16", "YUYV", 16, "YUYV"),
    UnicamFormat("UYVY8_1X16", "UYVY", 16, "UYVY"),
    UnicamFormat("YVYU8_1X16", "YVYU", 16, "YVYU"),
    UnicamFormat("VYUY8_1X16", "VYUY", 16, "VYUY"),
    UnicamFormat("RGB565_1X16", "RGB565", 16, "RGB565"),
    # labelled RGB24, but the CSI-2 RGB888 bytes arrive blue first (raspberrypi/linux#6068)
    UnicamFormat("RGB888_1X24", "RGB24", 24, "BGR"),
    UnicamFormat("BGR888_1X24", "BGR24", 24, "RGB"),
)}
#: V4L2 fourcc codes (the four characters) of the formats above.
FOURCC_CODES = {"YUYV": "YUYV", "UYVY": "UYVY", "YVYU": "YVYU", "VYUY": "VYUY",
                "RGB565": "RGBP", "RGB24": "RGB3", "BGR24": "BGR3"}
#: Bits per pixel on the bus, as tc358743_num_csi_lanes_needed counts them.
BITS_PER_PIXEL = {"UYVY8_1X16": 16, "RGB888_1X24": 24}


class Mode(Protocol):
    """A video mode as ``struct v4l2_bt_timings`` has it (:class:`device.capture.edid.Timing`)."""

    width: int
    height: int
    pixelclock: int

    @property
    def hblank(self) -> int: ...

    @property
    def vblank(self) -> int: ...


class LaneBudgetError(ValueError):
    """A mode the CSI-2 link cannot carry: STREAMON would fail (unicam: -EINVAL)."""


def _name(bus_format: str) -> str:
    return bus_format.removeprefix("MEDIA_BUS_FMT_")


def driver_fps(mode: Mode) -> int:
    """The frame rate tc358743's ``fps()`` computes: DIV_ROUND_CLOSEST(pixelclock,
    frame width * frame height), an integer (59.94 Hz is 60)."""
    frame = (mode.width + mode.hblank) * (mode.height + mode.vblank)
    if frame <= 0:
        return 0
    return (mode.pixelclock + frame // 2) // frame


def pll(link_frequency_hz: int, refclk_hz: int = REFCLK_HZ) -> tuple[int, int]:
    """``(pll_prd, pll_fbd)`` as tc358743_probe_of derives them from the link frequency.

    Raises ValueError where probe fails: a reference clock other than 26, 27 or 42 MHz, or a
    lane rate (twice the link frequency) outside 62.5 Mb/s .. 1 Gb/s.
    """
    if refclk_hz not in REFCLKS_HZ:
        raise ValueError(f"refclk = {refclk_hz} Hz: tc358743 takes 26, 27 or 42 MHz "
                         "(\"unsupported refclk rate\")")
    bps_pr_lane = 2 * link_frequency_hz
    if not MIN_BPS_PER_LANE <= bps_pr_lane <= MAX_BPS_PER_LANE:
        raise ValueError(f"link frequency {link_frequency_hz} Hz = {bps_pr_lane} b/s per lane: "
                         "tc358743 takes 62.5 Mb/s .. 1 Gb/s per lane (\"unsupported bps per "
                         "lane\", probe fails)")
    pll_prd = refclk_hz // 6_000_000
    pll_fbd = bps_pr_lane // refclk_hz * pll_prd  # C: (bps / refclk) * prd, integer
    return pll_prd, pll_fbd


def bps_per_lane(link_frequency_hz: int, refclk_hz: int = REFCLK_HZ) -> int:
    """The lane rate the bridge's PLL really runs at: (refclk / pll_prd) * pll_fbd (b/s).

    At 27 MHz: 297 MHz -> 594 Mb/s and 486 MHz -> 972 Mb/s exactly; 500 MHz -> 999 Mb/s.
    """
    pll_prd, pll_fbd = pll(link_frequency_hz, refclk_hz)
    return refclk_hz // pll_prd * pll_fbd


def has_dphy_timings(link_frequency_hz: int, *, downstream: bool = False,
                     refclk_hz: int = REFCLK_HZ) -> bool:
    """Whether tc358743_probe_of has D-PHY timings for this link frequency (mainline: 594 Mb/s
    only; ``downstream``: with the 972 Mb/s patch). The check is on ``2 * link_frequency``,
    before the PLL rounds it."""
    pll(link_frequency_hz, refclk_hz)  # probe's range checks first
    timed = TIMED_BPS_PER_LANE_DOWNSTREAM if downstream else TIMED_BPS_PER_LANE_MAINLINE
    return 2 * link_frequency_hz in timed


def stream_bps(mode: Mode, bus_format: str = BUS_FORMAT) -> int:
    """The bit rate of the active pixels, as tc358743_num_csi_lanes_needed counts it."""
    code = _name(bus_format)
    bits = 16 if code == "UYVY8_1X16" else 24  # the driver: UYVY 16, anything else 24
    return mode.width * mode.height * driver_fps(mode) * bits


def lanes_needed(mode: Mode, bus_format: str = BUS_FORMAT,
                 link_freq_hz: int = LINK_FREQUENCY_HZ, refclk_hz: int = REFCLK_HZ) -> int:
    """The lanes tc358743 drives for ``mode``: DIV_ROUND_UP(bps, bps_pr_lane)."""
    lane = bps_per_lane(link_freq_hz, refclk_hz)
    return -(-stream_bps(mode, bus_format) // lane)


def fits(mode: Mode, lanes: int = ZERO2W_LANES, link_freq: int = LINK_FREQUENCY_HZ,
         bus_format: str = BUS_FORMAT, refclk_hz: int = REFCLK_HZ) -> bool:
    """Whether unicam streams ``mode``: the bridge emits the bus format, and the lanes it needs
    are 1, 2 or 4 and no more than the ``lanes`` the receiver's DT gives it."""
    if _name(bus_format) not in BRIDGE_BUS_FORMATS:
        return False
    needed = lanes_needed(mode, bus_format, link_freq, refclk_hz)
    return needed in UNICAM_LANE_COUNTS and needed <= lanes


def _mode_name(mode: Mode) -> str:
    frame = (mode.width + mode.hblank) * (mode.height + mode.vblank)
    rate = mode.pixelclock / frame if frame else 0.0
    return f"{mode.width}x{mode.height}@{rate:.3g}"


def refusal(mode: Mode, lanes: int = ZERO2W_LANES, link_freq: int = LINK_FREQUENCY_HZ,
            bus_format: str = BUS_FORMAT, refclk_hz: int = REFCLK_HZ) -> str | None:
    """None where ``mode`` fits; else the one line that says why it is refused: the mode, the
    lanes it needs and the lanes there are."""
    code = _name(bus_format)
    if code not in BRIDGE_BUS_FORMATS:
        return (f"capture bus format {code}: tc358743 emits only "
                f"{' or '.join(BRIDGE_BUS_FORMATS)}")
    needed = lanes_needed(mode, bus_format, link_freq, refclk_hz)
    if needed in UNICAM_LANE_COUNTS and needed <= lanes:
        return None
    lane = bps_per_lane(link_freq, refclk_hz)
    why = (f"unicam runs 1, 2 or 4 lanes, not {needed}" if needed <= lanes
           else f"the receiver has {lanes}")
    return (f"capture mode {_mode_name(mode)} in {code} needs {needed} CSI-2 lanes at "
            f"{lane // 1_000_000} Mb/s per lane ({stream_bps(mode, code) / 1e6:.0f} Mb/s); "
            f"{why}: not streamed (STREAMON would fail with EINVAL); set the host to a mode "
            f"the EDID lists")


def check_lane_budget(mode: Mode, lanes: int = ZERO2W_LANES,
                      link_freq: int = LINK_FREQUENCY_HZ, bus_format: str = BUS_FORMAT,
                      refclk_hz: int = REFCLK_HZ, logger: logging.Logger | None = None) -> None:
    """Call before STREAMON: logs the refusal at WARNING and raises LaneBudgetError with it
    where ``mode`` does not fit; returns quietly where it does."""
    message = refusal(mode, lanes, link_freq, bus_format, refclk_hz)
    if message is not None:
        (logger or log).warning("%s", message)
        raise LaneBudgetError(message)


def fourcc_for(bus_format: str) -> str:
    """The V4L2 pixel format unicam (6.12) pairs with ``bus_format``; the video node must be set
    to it or STREAMON fails with EPIPE (unicam_video_link_validate)."""
    code = _name(bus_format)
    if code not in UNICAM_FORMATS:
        raise ValueError(f"bus format {code}: not in unicam's image formats "
                         f"({', '.join(UNICAM_FORMATS)})")
    return UNICAM_FORMATS[code].fourcc


def rgb_channel_order(fourcc: str, driver: str = UNICAM_DRIVER) -> tuple[int, int, int]:
    """Indices of R, G and B in a 3-byte pixel of ``fourcc`` frames from ``driver``.

    ``fourcc`` is a name (RGB24, BGR24) or its four characters (RGB3, BGR3). From unicam both
    are B,G,R in memory whatever the label, as a TC358743 only sends RGB888_1X24 (rule 7); from
    any other driver (a UVC dongle) the fourcc means what V4L2 defines.
    """
    names = {"RGB3": "RGB24", "BGR3": "BGR24"}
    name = names.get(fourcc, fourcc)
    if name not in ("RGB24", "BGR24"):
        raise ValueError(f"pixel format {fourcc!r}: not a 3-byte RGB format (RGB24, BGR24)")
    if driver == UNICAM_DRIVER or name == "BGR24":
        return (2, 1, 0)
    return (0, 1, 2)


def bytes_per_line(width: int, fourcc: str = "UYVY") -> int:
    """The line stride unicam gives a ``width``-pixel frame (unicam_calc_image_size_bpl)."""
    depth = {f.fourcc: f.depth for f in UNICAM_FORMATS.values()}
    names = {v: k for k, v in FOURCC_CODES.items()}
    depth_bits = depth[names.get(fourcc, fourcc)]
    align = UNICAM_IMAGE_BPL_ALIGNMENT
    return -(-(width * depth_bits // 8) // align) * align


def unicam_width(width: int) -> int:
    """The width unicam's TRY_FMT/S_FMT settles on: v4l_bound_align_image rounds it to the
    nearest multiple of 4 pixels, so a host mode whose width is not one (1366 -> 1368) leaves
    the video node and the bridge's pad different sizes, which unicam_video_link_validate
    refuses (EPIPE)."""
    half = UNICAM_WIDTH_ALIGNMENT // 2
    return (width + half) // UNICAM_WIDTH_ALIGNMENT * UNICAM_WIDTH_ALIGNMENT
