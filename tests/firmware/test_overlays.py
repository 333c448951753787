"""The Zero 2 W overlays: compiled with dtc, merged with fdtoverlay, read back from the tree."""

import re
import shutil
import subprocess

import pytest

from firmware import image, overlays

pytestmark = pytest.mark.skipif(
    not all(shutil.which(t) for t in ("dtc", "fdtoverlay", "fdtget")),
    reason="needs dtc, fdtoverlay and fdtget (apt-get install device-tree-compiler)",
)

# The nodes and labels of Debian's upstream bcm2837-rpi-zero-2-w.dtb that the overlays use,
# as they are there: usb in OTG mode, both unicam receivers disabled with an empty port.
BASE = """/dts-v1/;
/ {
    compatible = "raspberrypi,model-zero-2-w", "brcm,bcm2837";
    #address-cells = <1>;
    #size-cells = <1>;
    reserved-memory {
        #address-cells = <1>;
        #size-cells = <1>;
        ranges;
        cma: linux,cma {
            compatible = "shared-dma-pool";
            size = <0x4000000>;
            reusable;
            linux,cma-default;
        };
    };
    soc {
        #address-cells = <1>;
        #size-cells = <1>;
        gpio@7e200000 {
            i2c0_gpio44: i2c0-gpio44 { brcm,pins = <44 45>; brcm,function = <5>; };
        };
        i2c0: i2c@7e205000 {
            compatible = "brcm,bcm2835-i2c";
            reg = <0x7e205000 0x200>;
            #address-cells = <1>;
            #size-cells = <0>;
            status = "disabled";
        };
        csi1: csi@7e801000 {
            compatible = "brcm,bcm2835-unicam";
            reg = <0x7e801000 0x800>;
            brcm,num-data-lanes = <4>;
            status = "disabled";
            port { };
        };
        usb: usb@7e980000 {
            compatible = "brcm,bcm2835-usb";
            reg = <0x7e980000 0x10000>;
            dr_mode = "otg";
        };
    };
};
"""


def _dtb(tmp_path, text, name="base"):
    src = tmp_path / f"{name}.dts"
    src.write_text(text)
    out = tmp_path / f"{name}.dtb"
    subprocess.run(["dtc", "-@", "-q", "-I", "dts", "-O", "dtb", "-o", str(out), str(src)],
                   check=True)  # fmt: skip
    return out


def test_both_overlays_give_a_peripheral_port_and_the_bridge_bound_to_unicam(tmp_path):
    dtbos = overlays.compile_overlays(tmp_path / "overlays")
    assert [p.name for p in dtbos] == ["pinfactory-dwc2.dtbo", "pinfactory-tc358743.dtbo"]
    merged = overlays.merge(_dtb(tmp_path, BASE), dtbos, tmp_path / "merged.dtb")
    tree = overlays.inspect_merged(merged)
    assert tree.ok
    assert tree.usb_path == "/soc/usb@7e980000" and tree.usb_dr_mode == "peripheral"
    assert tree.bridge_path == "/soc/i2c@7e205000/tc358743@f"
    assert tree.bridge_compatible == "toshiba,tc358743" and tree.bridge_bus_status == "okay"
    assert tree.unicam_path == "/soc/csi@7e801000" and tree.unicam_status == "okay"
    assert tree.linked
    get = lambda path, prop, t="u": subprocess.run(  # noqa: E731
        ["fdtget", "-t", t, str(merged), path, prop], capture_output=True, text=True, check=True
    ).stdout.split()
    assert get("/soc/csi@7e801000", "brcm,num-data-lanes") == ["2"]  # the connector's lanes
    assert get("/soc/csi@7e801000/port/endpoint", "data-lanes") == ["1", "2"]
    assert get("/reserved-memory/linux,cma", "size", "x") == ["8000000"]  # 128 MB
    clock = get(tree.bridge_path, "clocks")[0]
    assert get("/tc358743-refclk", "phandle") == [clock]
    assert get("/tc358743-refclk", "clock-frequency") == ["27000000"]


def test_the_bridge_runs_at_the_link_frequency_the_driver_has_dphy_timings_for(tmp_path):
    from device.capture import csi_model

    dtbos = overlays.compile_overlays(tmp_path / "overlays")
    merged = overlays.merge(_dtb(tmp_path, BASE), dtbos, tmp_path / "merged.dtb")
    tree = overlays.inspect_merged(merged)
    get = lambda path, prop: subprocess.run(  # noqa: E731
        ["fdtget", "-t", "u", str(merged), path, prop], capture_output=True, text=True,
        check=True).stdout.split()
    high, low = map(int, get(f"{tree.bridge_path}/port/endpoint", "link-frequencies"))
    link_frequency = high << 32 | low  # /bits/ 64, big-endian cells
    assert link_frequency == csi_model.LINK_FREQUENCY_HZ == 297_000_000
    assert csi_model.has_dphy_timings(link_frequency)  # 594 Mb/s: no "untested bps per lane"
    refclk = int(get("/tc358743-refclk", "clock-frequency")[0])
    assert csi_model.bps_per_lane(link_frequency, refclk) == 594_000_000
    lanes = get(f"{tree.bridge_path}/port/endpoint", "data-lanes")
    assert len(lanes) == csi_model.ZERO2W_LANES == 2


def test_the_base_tree_alone_or_with_dwc2_only_is_not_a_capture_path(tmp_path):
    base = _dtb(tmp_path, BASE)
    bare = overlays.inspect_merged(base)
    assert bare.usb_dr_mode == "otg" and bare.bridge_path is None and not bare.ok
    (dwc2,) = overlays.compile_overlays(tmp_path, ("pinfactory-dwc2",))
    half = overlays.inspect_merged(overlays.merge(base, [dwc2], tmp_path / "half.dtb"))
    assert half.usb_dr_mode == "peripheral"
    assert half.unicam_status == "disabled" or half.unicam_path is None
    assert not half.linked and not half.ok


def test_a_base_tree_without_the_labels_fails_to_merge_with_the_reason(tmp_path):
    no_csi = re.sub(r"csi1: csi@7e801000 \{.*?port \{ \};\s*\};", "", BASE, flags=re.S)
    assert "csi1" not in no_csi
    dtbos = overlays.compile_overlays(tmp_path / "overlays")
    with pytest.raises(RuntimeError, match="fdtoverlay failed"):
        overlays.merge(_dtb(tmp_path, no_csi), dtbos, tmp_path / "merged.dtb")


def test_an_unknown_overlay_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="'pinfactory-hdmi'"):
        overlays.compile_overlays(tmp_path, ("pinfactory-hdmi",))


def test_image_config_names_only_the_overlays_the_image_builds():
    text = (image.DATA / image.IMAGE_BOOT_SNIPPET).read_text()
    named = [ln.split("=", 1)[1] for ln in text.splitlines() if ln.startswith("dtoverlay=")]
    assert named == list(overlays.OVERLAYS)
    assert all((overlays.SOURCES / f"{n}.dts").is_file() for n in named)
    cfg = image.boot_config("vmlinuz-6.12.117+deb13-arm64", "initrd.img-6.12.117+deb13-arm64")
    settings = [ln for ln in cfg.splitlines() if ln and not ln.startswith("#")]
    assert "upstream_kernel=1" in settings and not any("vc4-kms-v3d" in ln for ln in settings)
    assert [ln for ln in cfg.splitlines() if ln.startswith("dtoverlay=")] == [
        f"dtoverlay={n}" for n in overlays.OVERLAYS
    ]
