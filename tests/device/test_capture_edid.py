"""The capture EDID, decoded back field by field as the EDID 1.4 standard lays it out."""

import pytest

from device.capture.edid import (
    CEA_480P60,
    CEA_720P60,
    CEA_1080P30,
    CEA_1080P50,
    CEA_1080P60,
    DEVICE_TIMINGS,
    Timing,
    build_edid,
    detailed_timing,
    fitting_timings,
)


def decode_dtd(d: bytes) -> dict:
    """A detailed timing descriptor's fields (VESA E-EDID 1.4, section 3.10.2)."""
    return {
        "pixelclock": int.from_bytes(d[0:2], "little") * 10_000,
        "width": d[2] | (d[4] >> 4) << 8, "hblank": d[3] | (d[4] & 0xF) << 8,
        "height": d[5] | (d[7] >> 4) << 8, "vblank": d[6] | (d[7] & 0xF) << 8,
        "hfrontporch": d[8] | (d[11] >> 6) << 8, "hsync": d[9] | (d[11] >> 4 & 3) << 8,
        "vfrontporch": d[10] >> 4 | (d[11] >> 2 & 3) << 4,
        "vsync": d[10] & 0xF | (d[11] & 3) << 4,
        "size_mm": (d[12] | (d[14] >> 4) << 8, d[13] | (d[14] & 0xF) << 8),
        "interlaced": bool(d[17] & 0x80), "sync": d[17] >> 3 & 3,
        "vsync_positive": bool(d[17] & 4), "hsync_positive": bool(d[17] & 2),
    }


def decode(edid: bytes) -> dict:
    assert len(edid) == 128
    assert edid[:8] == b"\x00\xff\xff\xff\xff\xff\xff\x00"
    mfg = int.from_bytes(edid[8:10], "big")
    descriptors = [edid[54 + 18 * i:72 + 18 * i] for i in range(4)]
    out = {"checksum_ok": sum(edid) % 256 == 0, "version": (edid[18], edid[19]),
           "manufacturer": "".join(chr((mfg >> s & 31) + 64) for s in (10, 5, 0)),
           "year": 1990 + edid[17], "digital": bool(edid[20] & 0x80), "input": edid[20],
           "features": edid[24], "established_640x480": bool(edid[35] & 0x20),
           "extensions": edid[126], "dtds": [], "text": {}, "ranges": None}
    for d in descriptors:
        if d[0] or d[1]:
            out["dtds"].append(decode_dtd(d))
        elif d[3] in (0xFC, 0xFF, 0xFE):
            out["text"][d[3]] = d[5:].split(b"\n")[0].decode("ascii")
        elif d[3] == 0xFD:
            out["ranges"] = {"v_hz": (d[5], d[6]), "h_khz": (d[7], d[8]), "clock_mhz": d[9] * 10}
    return out


def test_the_device_edid_is_a_valid_1_4_block_with_the_encodable_modes_preferred_first():
    info = decode(build_edid())
    assert info["checksum_ok"] and info["version"] == (1, 4) and info["extensions"] == 0
    assert info["manufacturer"] == "PNF" and info["year"] == 2026
    assert info["digital"] and info["input"] == 0x80 | 0x20 | 0x2  # 8 bits/colour, HDMI-a
    assert info["features"] & 0b10  # the first DTD is the preferred mode
    assert info["text"][0xFC] == "pinfactory" and info["established_640x480"]
    modes = [(d["width"], d["height"]) for d in info["dtds"]]
    # 720p60 preferred; 1080p60 (4 lanes in UYVY at 594 Mb/s) and 1080p50 (3) left out
    assert modes == [(1280, 720), (1920, 1080), (640, 480)]
    assert DEVICE_TIMINGS == (CEA_720P60, CEA_1080P30, CEA_480P60)
    rates = []
    for d, t in zip(info["dtds"], DEVICE_TIMINGS, strict=True):
        assert d["pixelclock"] == t.pixelclock // 10_000 * 10_000 and d["hblank"] == t.hblank
        assert d["vblank"] == t.vblank and d["hfrontporch"] == t.hfrontporch
        assert d["hsync"] == t.hsync and d["vsync"] == t.vsync
        assert d["vfrontporch"] == t.vfrontporch and d["sync"] == 0b11  # digital separate
        assert d["size_mm"] == (530, 300) and not d["interlaced"]
        rates.append(d["pixelclock"] / ((d["width"] + d["hblank"]) * (d["height"] + d["vblank"])))
    assert rates == [pytest.approx(60.0, abs=0.1), pytest.approx(30.0, abs=0.1),
                     pytest.approx(60.0, abs=0.1)]
    assert info["dtds"][0]["hsync_positive"] and info["dtds"][0]["vsync_positive"]
    assert not info["dtds"][2]["hsync_positive"] and not info["dtds"][2]["vsync_positive"]


def test_the_modes_follow_the_lanes_link_frequency_and_bus_format():
    modes = lambda **kw: [(d["width"], d["height"], round(d["pixelclock"] / (  # noqa: E731
        (d["width"] + d["hblank"]) * (d["height"] + d["vblank"])))) for d in
        decode(build_edid(**kw))["dtds"]]
    assert modes() == [(1280, 720, 60), (1920, 1080, 30), (640, 480, 60)]
    # 972 Mb/s (the downstream timing patch): 1080p50 UYVY fits 2 lanes, 1080p60 needs 3
    assert modes(link_frequency_hz=486_000_000) == [(1280, 720, 60), (1920, 1080, 50),
                                                    (1920, 1080, 30)]
    # 4 lanes at 594 Mb/s: 1080p60 UYVY needs exactly 4; 1080p50 needs 3, which unicam refuses
    assert modes(lanes=4) == [(1280, 720, 60), (1920, 1080, 60), (1920, 1080, 30)]
    # RGB888 on 2 lanes at 594 Mb/s: 720p60 needs 3 lanes, only 480p60 is left
    assert modes(bus_format="RGB888_1X24") == [(640, 480, 60)]
    assert fitting_timings(lanes=2, bus_format="RGB888_1X24") == (CEA_480P60,)
    assert modes(version=3) == [(1280, 720, 60), (1920, 1080, 30)]  # 1.3: two DTDs + ranges
    with pytest.raises(ValueError, match="no mode of .* fits 1 CSI-2 lanes"):
        fitting_timings([CEA_1080P60, CEA_1080P50], lanes=1)


def test_a_given_mode_that_does_not_fit_is_refused_with_the_lanes_it_needs():
    with pytest.raises(ValueError, match=r"timing 1920x1080@60 is not advertised: capture mode "
                                         r"1920x1080@60 in UYVY8_1X16 needs 4 CSI-2 lanes .* "
                                         r"the receiver has 2"):
        build_edid([CEA_720P60, CEA_1080P60])
    # no CSI-2 budget (a UVC dongle, vivid): the timings are taken as given
    assert len(decode(build_edid([CEA_1080P60, CEA_1080P50], lanes=None))["dtds"]) == 2


def test_edid_1_3_carries_the_range_limits_it_requires():
    info = decode(build_edid([CEA_1080P60, CEA_720P60], version=3, name="capture-13",
                             lanes=None))
    assert info["checksum_ok"] and info["version"] == (1, 3)
    assert info["text"][0xFC] == "capture-13" and len(info["dtds"]) == 2
    assert info["ranges"] == {"v_hz": (60, 60), "h_khz": (45, 68), "clock_mhz": 150}
    assert not info["established_640x480"]


def test_every_byte_counts_in_the_checksum():
    edid = bytearray(build_edid([CEA_720P60], serial=12345))
    assert sum(edid) % 256 == 0
    edid[60] ^= 1
    assert sum(edid) % 256 != 0
    assert decode(build_edid([CEA_480P60]))["ranges"]["v_hz"] == (59, 60)  # 59.94 Hz


@pytest.mark.parametrize("kwargs, message", [
    ({"timings": []}, r"timings: 0 given; an EDID base block holds 1 to 3"),
    ({"timings": DEVICE_TIMINGS, "version": 3}, r"EDID 1\.3 needs the name and range limits"),
    ({"timings": [CEA_1080P30], "bus_format": "RGB888_1X24"}, r"needs 3 CSI-2 lanes"),
    ({"manufacturer": "pf1"}, r"manufacturer = 'pf1': must be three letters A-Z"),
    ({"name": "a-name-that-is-too-long"}, r"at most 13 characters"),
    ({"version": 5}, r"version = 5: EDID 1\.3 or 1\.4"),
])
def test_bad_edid_requests_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        build_edid(**kwargs)


def test_a_timing_that_a_descriptor_cannot_hold_is_named():
    wide = Timing(4096, 88, 44, 148, 2160, 8, 10, 72, 297_000_000)
    with pytest.raises(ValueError, match=r"width = 4096 does not fit 12 bits \(max 4095\)"):
        detailed_timing(wide)
    with pytest.raises(ValueError, match=r"pixelclock = 5000: must be in 10 kHz\.\.655\.35 MHz"):
        detailed_timing(Timing(640, 16, 96, 48, 480, 10, 2, 33, 5000))
