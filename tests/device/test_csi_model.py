"""The CSI-2 model (device.capture.csi_model) against the numbers of tc358743.c and
bcm2835-unicam.c: the lane formula, the PLL, the D-PHY timing table, the formats and byte
orders unicam has, and the refusal logged before STREAMON."""

import logging

import pytest

from device.capture import csi_model as m
from device.capture.edid import (
    CEA_480P60,
    CEA_720P60,
    CEA_1080P30,
    CEA_1080P50,
    CEA_1080P60,
    Timing,
)

UYVY, RGB = "UYVY8_1X16", "RGB888_1X24"
F594, F972 = 297_000_000, 486_000_000  # link frequencies: lane rate / 2 (DDR)


def test_the_pll_gives_the_lane_rates_of_the_driver():
    # tc358743_probe_of: pll_prd = 27 MHz / 6 MHz = 4; pll_fbd = bps / refclk * prd
    assert m.pll(F594) == (4, 88) and m.pll(F972) == (4, 144)
    assert m.bps_per_lane(F594) == 594_000_000 and m.bps_per_lane(F972) == 972_000_000
    assert m.bps_per_lane(500_000_000) == 999_000_000  # 1000/27 truncates to 37, * 4 = 148
    assert m.pll(F594, 26_000_000) == (4, 88)  # 26 MHz: (594 / 26 = 22) * 4
    assert m.bps_per_lane(F594, 26_000_000) == 572_000_000  # 6.5 MHz * 88: slower than asked
    with pytest.raises(ValueError, match="unsupported bps per lane"):
        m.pll(600_000_000)  # 1.2 Gb/s per lane
    with pytest.raises(ValueError, match="unsupported bps per lane"):
        m.pll(30_000_000)  # 60 Mb/s
    with pytest.raises(ValueError, match="unsupported refclk rate"):
        m.pll(F594, 24_000_000)


def test_the_shipped_driver_has_dphy_timings_for_594_mbps_only():
    assert m.SUPPORTED_LINK_FREQUENCIES == (297_000_000,)
    assert m.has_dphy_timings(F594)
    assert not m.has_dphy_timings(F972)  # mainline: "untested bps per lane", 594's constants
    assert m.has_dphy_timings(F972, downstream=True)  # with the Raspberry Pi 972 Mb/s patch
    assert not m.has_dphy_timings(250_000_000, downstream=True)


@pytest.mark.parametrize("mode, bus, freq, lanes", [
    # bps = width * height * fps * bpp over the lane rate, rounded up
    (CEA_1080P60, RGB, F972, 4),  # 2985.984 Mb/s / 972 = 3.07
    (CEA_1080P60, UYVY, F972, 3),  # 1990.656 / 972 = 2.05
    (CEA_1080P50, UYVY, F972, 2),  # 1658.88 / 972 = 1.71: "1080P50 UYVY over 2-lane"
    (CEA_720P60, RGB, F972, 2),  # 1327.104 / 972 = 1.37
    (CEA_1080P60, UYVY, F594, 4),  # 1990.656 / 594 = 3.35: "594 Mbps for 4-lane 1080p60"
    (CEA_1080P60, RGB, F594, 6),  # 5.03: more than the chip's 4 lanes
    (CEA_720P60, UYVY, F594, 2),  # 884.736 / 594 = 1.49: "594 Mbps for ... 2-lane 720p60"
    (CEA_720P60, RGB, F594, 3),  # 1327.104 / 594 = 2.23
    (CEA_1080P30, UYVY, F594, 2),  # 995.328 / 594 = 1.68
    (CEA_1080P50, UYVY, F594, 3),  # 1658.88 / 594 = 2.79
    (CEA_480P60, UYVY, F594, 1),  # 294.912 / 594 = 0.50
])
def test_lanes_needed_is_the_drivers_formula(mode, bus, freq, lanes):
    assert m.lanes_needed(mode, bus, freq) == lanes


def test_the_frame_rate_is_the_drivers_rounded_integer():
    # 1080p59.94: 148.35 MHz over 2200 x 1125 = 59.94 Hz, counted as 60 by fps()
    p5994 = Timing(1920, 88, 44, 148, 1080, 4, 5, 36, 148_351_648)
    assert m.driver_fps(p5994) == 60 and m.driver_fps(CEA_480P60) == 60
    assert m.stream_bps(p5994, UYVY) == m.stream_bps(CEA_1080P60, UYVY) == 1_990_656_000
    assert m.stream_bps(CEA_1080P60, "YUYV8_1X16") == 2_985_984_000  # not UYVY: 24 bits


def test_fits_follows_the_receivers_lanes_and_its_lane_counts():
    assert m.fits(CEA_720P60, 2, F594, UYVY) and m.fits(CEA_1080P30, 2, F594, UYVY)
    assert not m.fits(CEA_1080P60, 2, F594, UYVY)  # 4 > 2
    assert not m.fits(CEA_720P60, 2, F594, RGB)  # 3 > 2
    assert m.fits(CEA_1080P60, 4, F594, UYVY)  # a 4-lane CM4: exactly 4
    # unicam_num_data_lanes takes 1, 2 or 4: 3 lanes are refused even on a 4-lane receiver
    assert m.lanes_needed(CEA_1080P50, UYVY, F594) == 3
    assert not m.fits(CEA_1080P50, 4, F594, UYVY)
    assert not m.fits(CEA_720P60, 2, F594, "YUYV8_1X16")  # the bridge does not emit it


def test_a_mode_that_does_not_fit_is_refused_at_warning_level_naming_the_lanes(caplog):
    assert m.refusal(CEA_720P60) is None
    m.check_lane_budget(CEA_720P60)  # fits: nothing logged, nothing raised
    assert not caplog.records
    with caplog.at_level(logging.WARNING, logger="device.capture.csi_model"):
        with pytest.raises(m.LaneBudgetError) as err:
            m.check_lane_budget(CEA_1080P60, lanes=2, link_freq=F594, bus_format=UYVY)
    message = str(err.value)
    assert message.startswith("capture mode 1920x1080@60 in UYVY8_1X16 needs 4 CSI-2 lanes at "
                              "594 Mb/s per lane (1991 Mb/s); the receiver has 2")
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [(logging.WARNING, message)]
    assert "unicam runs 1, 2 or 4 lanes, not 3" in m.refusal(CEA_1080P50, 4, F594, UYVY)
    assert m.refusal(CEA_720P60, bus_format="UYVY8_2X8") == (
        "capture bus format UYVY8_2X8: tc358743 emits only RGB888_1X24 or UYVY8_1X16")


def test_unicam_pairs_each_bus_code_with_one_fourcc():
    assert m.fourcc_for(UYVY) == "UYVY" and m.fourcc_for("MEDIA_BUS_FMT_UYVY8_1X16") == "UYVY"
    assert m.fourcc_for(RGB) == "RGB24" and m.fourcc_for("BGR888_1X24") == "BGR24"
    assert m.fourcc_for("YUYV8_1X16") == "YUYV" and m.UNICAM_FORMATS[UYVY].depth == 16
    with pytest.raises(ValueError, match="UYVY8_2X8: not in unicam's image formats"):
        m.fourcc_for("UYVY8_2X8")  # upstream unicam has the 1X16 codes only


def test_rgb888_from_unicam_is_blue_first_whatever_the_label():
    assert m.UNICAM_FORMATS[RGB].memory_order == "BGR"  # raspberrypi/linux#6068
    assert m.rgb_channel_order("RGB24") == m.rgb_channel_order("RGB3") == (2, 1, 0)
    assert m.rgb_channel_order("BGR24") == (2, 1, 0)  # the relabelled (fixed) kernels
    assert m.rgb_channel_order("RGB24", driver="uvcvideo") == (0, 1, 2)  # means what it says
    assert m.rgb_channel_order("BGR3", driver="uvcvideo") == (2, 1, 0)
    with pytest.raises(ValueError, match="not a 3-byte RGB format"):
        m.rgb_channel_order("UYVY")


def test_unicam_aligns_width_and_stride():
    assert m.bytes_per_line(1280) == 2560 and m.bytes_per_line(1920, "UYVY") == 3840
    assert m.bytes_per_line(1366, "UYVY") == 2752  # 2732 rounded up to 32 bytes
    assert m.bytes_per_line(1366, "RGB3") == 4128  # 4098 -> 4128
    assert m.unicam_width(1366) == 1368 and m.unicam_width(1280) == 1280
