"""An EDID for the capture bridge: what the device tells a host it can show.

An HDMI/DP-to-CSI bridge (the TC358743) holds no EDID of its own: until one is loaded
(``VIDIOC_S_EDID``) the host sees no display and sends nothing. :func:`build_edid` writes a
128-byte EDID 1.4 (or 1.3) base block with a detailed timing descriptor for each mode the
device can encode, the first one preferred, and a valid checksum.

A mode is only worth advertising if it reaches memory: the TC358743 sends every active pixel
over the CSI-2 lanes, and a mode that needs more lanes than the receiver has is refused at
STREAMON (:mod:`device.capture.csi_model` has the driver's rules). So by default the EDID lists
only the modes of :data:`CANDIDATE_TIMINGS` that fit the configured lanes, link frequency and
bus format (the Zero 2 W: 2 lanes, 297 MHz = 594 Mb/s per lane, UYVY), 720p60 first and
preferred. At those settings 1080p60 (4 lanes in UYVY) and 1080p50 (3) are left out, as PiKVM's
EDID for 2-lane boards leaves them out.

:class:`Timing` holds one mode's timings with the field names of the kernel's
``struct v4l2_bt_timings``, so the same object describes a mode to the EDID, to
``VIDIOC_S_DV_TIMINGS`` and to :func:`device.capture.v4l2.dv_timings_hz`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from device.capture import csi_model

HEADER = bytes([0x00, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x00])
BLOCK = 128
DESCRIPTORS_AT = 54  # four 18-byte descriptors from byte 54 to 125
DESCRIPTOR_LENGTH = 18
VSYNC_POS_POL, HSYNC_POS_POL = 1 << 0, 1 << 1  # V4L2_DV_VSYNC_POS_POL, V4L2_DV_HSYNC_POS_POL
# The sRGB primaries and D65 white point (CIE x, y): what an sRGB display reports.
SRGB_CHROMATICITY = ((0.640, 0.330), (0.300, 0.600), (0.150, 0.060), (0.3127, 0.3290))
INTERFACE_HDMI_A = 0x2  # EDID 1.4 byte 20, bits 3..0


@dataclass(frozen=True)
class Timing:
    """One progressive video mode's timings, named as in ``struct v4l2_bt_timings``."""

    width: int
    hfrontporch: int
    hsync: int
    hbackporch: int
    height: int
    vfrontporch: int
    vsync: int
    vbackporch: int
    pixelclock: int  # Hz
    polarities: int = 0  # VSYNC_POS_POL | HSYNC_POS_POL bits
    interlaced: int = 0
    il_vfrontporch: int = 0
    il_vsync: int = 0
    il_vbackporch: int = 0
    flags: int = 0

    @property
    def hblank(self) -> int:
        return self.hfrontporch + self.hsync + self.hbackporch

    @property
    def vblank(self) -> int:
        return self.vfrontporch + self.vsync + self.vbackporch

    @property
    def refresh_hz(self) -> float:
        return self.pixelclock / ((self.width + self.hblank) * (self.height + self.vblank))

    def __str__(self) -> str:
        return f"{self.width}x{self.height}@{self.refresh_hz:.3g}"


# CEA-861 VIC 16, 31, 34, 4 and 1 (the last is also DMT 640x480@60).
CEA_1080P60 = Timing(1920, 88, 44, 148, 1080, 4, 5, 36, 148_500_000,
                     VSYNC_POS_POL | HSYNC_POS_POL)
CEA_1080P50 = Timing(1920, 528, 44, 148, 1080, 4, 5, 36, 148_500_000,
                     VSYNC_POS_POL | HSYNC_POS_POL)
CEA_1080P30 = Timing(1920, 88, 44, 148, 1080, 4, 5, 36, 74_250_000,
                     VSYNC_POS_POL | HSYNC_POS_POL)
CEA_720P60 = Timing(1280, 110, 40, 220, 720, 5, 5, 20, 74_250_000, VSYNC_POS_POL | HSYNC_POS_POL)
CEA_480P60 = Timing(640, 16, 96, 48, 480, 10, 2, 33, 25_175_000)
#: The modes the device would advertise, in order of preference, before the lane budget.
CANDIDATE_TIMINGS = (CEA_720P60, CEA_1080P60, CEA_1080P50, CEA_1080P30, CEA_480P60)
#: The CSI-2 link the default EDID is sized for: the Zero 2 W's, in UYVY.
LANES = csi_model.ZERO2W_LANES
LINK_FREQUENCY_HZ = csi_model.LINK_FREQUENCY_HZ
BUS_FORMAT = csi_model.BUS_FORMAT
MAX_TIMINGS = 3  # DTD slots beside the display name


def fitting_timings(candidates: Sequence[Timing] = CANDIDATE_TIMINGS, *,
                    lanes: int = LANES, link_frequency_hz: int = LINK_FREQUENCY_HZ,
                    bus_format: str = BUS_FORMAT, limit: int = MAX_TIMINGS) -> tuple[Timing, ...]:
    """The first `limit` of `candidates` that the CSI-2 link carries (csi_model.fits)."""
    fit = tuple(t for t in candidates
                if csi_model.fits(t, lanes, link_frequency_hz, bus_format))
    if not fit:
        raise ValueError(f"no mode of {', '.join(map(str, candidates))} fits {lanes} CSI-2 "
                         f"lanes at {link_frequency_hz} Hz in {bus_format}")
    return fit[:limit]


#: The modes the device encodes, the preferred first: on 2 lanes at 594 Mb/s in UYVY,
#: 720p60, 1080p30 and 480p60.
DEVICE_TIMINGS = fitting_timings()

# What each DTD field can hold: (timing field, bits).
_DTD_LIMITS = (("width", 12), ("hblank", 12), ("height", 12), ("vblank", 12),
               ("hfrontporch", 10), ("hsync", 10), ("vfrontporch", 6), ("vsync", 6))


def _manufacturer_id(code: str) -> bytes:
    if len(code) != 3 or not all("A" <= c <= "Z" for c in code):
        raise ValueError(f"manufacturer = {code!r}: must be three letters A-Z")
    value = 0
    for c in code:
        value = value << 5 | (ord(c) - ord("A") + 1)
    return value.to_bytes(2, "big")


def _chromaticity(points: Sequence[tuple[float, float]]) -> bytes:
    values = [round(v * 1024) & 0x3FF for point in points for v in point]  # rx ry gx gy ...
    low = [v & 0b11 for v in values]
    first = low[0] << 6 | low[1] << 4 | low[2] << 2 | low[3]
    second = low[4] << 6 | low[5] << 4 | low[6] << 2 | low[7]
    return bytes([first, second] + [v >> 2 for v in values])


def detailed_timing(t: Timing, size_mm: tuple[int, int] = (0, 0)) -> bytes:
    """The 18-byte detailed timing descriptor of ``t`` (digital separate sync)."""
    if t.interlaced:
        raise ValueError(f"timing {t}: interlaced modes are not advertised")
    if not 10_000 <= t.pixelclock <= 655_350_000:
        raise ValueError(f"pixelclock = {t.pixelclock}: must be in 10 kHz..655.35 MHz")
    for name, bits in _DTD_LIMITS:
        value = getattr(t, name)
        if not 0 <= value < 1 << bits:
            raise ValueError(f"timing {t}: {name} = {value} does not fit {bits} bits "
                             f"(max {(1 << bits) - 1})")
    w_mm, h_mm = size_mm
    # stored in 10 kHz units: 25.175 MHz (640x480) is sent as 25.17, as displays do
    clock = (t.pixelclock // 10_000).to_bytes(2, "little")
    sync = 0b11 << 3  # digital separate sync
    if t.polarities & VSYNC_POS_POL:
        sync |= 1 << 2
    if t.polarities & HSYNC_POS_POL:
        sync |= 1 << 1
    return clock + bytes([
        t.width & 0xFF, t.hblank & 0xFF, (t.width >> 8) << 4 | t.hblank >> 8,
        t.height & 0xFF, t.vblank & 0xFF, (t.height >> 8) << 4 | t.vblank >> 8,
        t.hfrontporch & 0xFF, t.hsync & 0xFF, (t.vfrontporch & 0xF) << 4 | (t.vsync & 0xF),
        (t.hfrontporch >> 8) << 6 | (t.hsync >> 8) << 4 | (t.vfrontporch >> 4) << 2
        | t.vsync >> 4,
        w_mm & 0xFF, h_mm & 0xFF, (w_mm >> 8) << 4 | h_mm >> 8,
        0, 0, sync,
    ])


def _text_descriptor(tag: int, text: str) -> bytes:
    data = text.encode("ascii")
    if len(data) > 13:
        raise ValueError(f"descriptor text {text!r}: at most 13 characters")
    if len(data) < 13:
        data += b"\n" + b" " * (12 - len(data))  # terminated by LF, padded with spaces
    return bytes([0, 0, 0, tag, 0]) + data


def _range_limits(timings: Sequence[Timing], version: int) -> bytes:
    rates = [t.refresh_hz for t in timings]
    hfreqs = [t.pixelclock / (t.width + t.hblank) / 1e3 for t in timings]
    clock = max(t.pixelclock for t in timings)
    return bytes([0, 0, 0, 0xFD, 0,
                  int(min(rates)), -int(-max(rates) // 1), int(min(hfreqs)),
                  -int(-max(hfreqs) // 1), -(-clock // 10_000_000),
                  0x01 if version == 4 else 0x00,  # 1.4: range limits only; 1.3: GTF
                  0x0A]) + b" " * 6


def build_edid(timings: Sequence[Timing] | None = None, *, name: str = "pinfactory",
               manufacturer: str = "PNF", product: int = 1, serial: int = 0,
               year: int = 2026, size_cm: tuple[int, int] = (53, 30),
               version: int = 4, lanes: int | None = LANES,
               link_frequency_hz: int = LINK_FREQUENCY_HZ,
               bus_format: str = BUS_FORMAT) -> bytes:
    """A 128-byte EDID base block advertising ``timings`` (1 to 3; the first preferred).

    ``timings`` None: the :data:`CANDIDATE_TIMINGS` that fit ``lanes`` CSI-2 lanes at
    ``link_frequency_hz`` in ``bus_format`` (:data:`DEVICE_TIMINGS` at the defaults; two for
    EDID 1.3). Given timings must each fit too, or ValueError names the one that does not;
    ``lanes=None`` skips the lane budget (a receiver without CSI-2 lanes: a UVC dongle, vivid).

    The four descriptors are the modes' detailed timings, the display name and, for EDID 1.3
    (``version=3``, where it is required) or where a slot is left, the range limits.
    """
    if version not in (3, 4):
        raise ValueError(f"version = {version}: EDID 1.3 or 1.4 (3 or 4)")
    if timings is None:
        timings = (CANDIDATE_TIMINGS[:MAX_TIMINGS] if lanes is None else
                   fitting_timings(lanes=lanes, link_frequency_hz=link_frequency_hz,
                                   bus_format=bus_format))
        timings = timings[:2] if version == 3 else timings
    elif lanes is not None:
        for t in timings:
            message = csi_model.refusal(t, lanes, link_frequency_hz, bus_format)
            if message is not None:
                raise ValueError(f"timing {t} is not advertised: {message}")
    if not 1 <= len(timings) <= 3:
        raise ValueError(f"timings: {len(timings)} given; an EDID base block holds 1 to 3 "
                         "beside the name")
    if version == 3 and len(timings) > 2:
        raise ValueError(f"timings: {len(timings)} given; EDID 1.3 needs the name and range "
                         "limits descriptors, which leave room for 2")
    if not 1990 <= year <= 2245:
        raise ValueError(f"year = {year}: must be in 1990..2245")
    w_cm, h_cm = size_cm
    block = bytearray(HEADER)
    block += _manufacturer_id(manufacturer)
    block += product.to_bytes(2, "little") + serial.to_bytes(4, "little")
    block += bytes([0, year - 1990, 1, version])
    # digital input; 1.4 also names 8 bits per colour and the HDMI-a interface
    block.append(0x80 | (0b010 << 4 | INTERFACE_HDMI_A if version == 4 else 0))
    block += bytes([w_cm, h_cm, 120])  # gamma 2.2, stored as (gamma * 100) - 100
    # features: RGB colour; the first DTD is the preferred mode; sRGB colour space
    block.append((0b01 << 3 if version == 3 else 0) | 1 << 1 | 1 << 2)
    block += _chromaticity(SRGB_CHROMATICITY)
    block += bytes([0x20 if any(t == CEA_480P60 for t in timings) else 0, 0, 0])
    block += b"\x01\x01" * 8  # no standard timings
    size_mm = (w_cm * 10, h_cm * 10)
    descriptors = [detailed_timing(t, size_mm) for t in timings]
    descriptors.append(_text_descriptor(0xFC, name))
    if len(descriptors) < 4:
        descriptors.append(_range_limits(timings, version))
    while len(descriptors) < 4:
        descriptors.append(bytes([0, 0, 0, 0x10]) + bytes(14))  # dummy descriptor
    for d in descriptors:
        block += d
    block.append(0)  # no extension blocks
    block.append(-sum(block) & 0xFF)
    assert len(block) == BLOCK
    return bytes(block)
