"""Build the edge image (or take one) and boot it under qemu-system-aarch64 until ready.

The kernel and initrd are read out of the image's FAT partition with mtools (no loop mount)
and booted on ``-M virt -cpu cortex-a53`` with the image as a virtio disk (``-snapshot``, so
the image is not changed). A ``pinfactory-firstboot.toml`` is put on a copy of the image's boot
partition first, so the first-boot service runs too. ``dummy_hcd`` is loaded from the kernel
command line to give the gadget service a UDC, as dwc2 does on the Pi. The boot counts as
ready when the serial console shows ``--marker`` (default: systemd starting the device
runtime, which it reports only after the runtime's READY=1). Build and boot durations and
the pinfactory lines seen on the console go to ``bench/results/image_check.json``.

Before booting, the check reads the image itself: the Zero 2 W device tree and the compiled
overlays out of the FAT partition, merged with ``fdtoverlay`` in the order ``config.txt``
names them (USB mode and the bridge-to-unicam link read back from the merged tree); and, with
``debugfs`` on the root partition, the kernel modules the gadget and capture need and the
linuxpy package, beside the imports the build ran in the rootfs.

The USB link and the boot config are read out of the image too (:func:`usb_link` and
:func:`boot_config_kept`): the usb0 ``.network`` file and the systemd-networkd enablement
links in the rootfs, the udev rule and the gadget unit's ``[Unit]`` dependencies (bound to and
after the UDC's device unit, wanted by no target), ``/etc/default/raspi-firmware-custom`` and
``raspi-extra-cmdline`` beside the ``config.txt`` and ``cmdline.txt`` on the FAT partition, and
the packages on hold in ``var/lib/dpkg/status``. In the boot, a probe unit put on the booted
copy only (``--no-probe``: none) writes what the console cannot show to the copy's FAT
partition, read back after the boot: when the UDC's device unit became active and when the
gadget unit started, usb0's address and networkd's journal, and the address the device's DHCP
server gives the host side of the same link (dummy_hcd's, in the same kernel).

    .venv/bin/python -m bench.image_check [--image build/pinfactory.img] [--timeout 900]
                                          [--no-boot] [--no-probe] [--probe-timeout 240]
"""

from __future__ import annotations

import argparse
import json
import re
import selectors
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import table, write_result
from firmware.image import (
    CMDLINE_EXTRA,
    DATA,
    KERNEL_HOLD,
    NETWORKD_LINKS,
    RASPI_EXTRA_CMDLINE,
    RASPI_FIRMWARE_CUSTOM,
    RASPI_FIRMWARE_DEFAULTS,
    USB0_NETWORK,
    ZERO_2_W_DTB,
)
from firmware.overlays import inspect_merged, merge

MARKER = r"Started pinfactory-device"  # the unit reached READY=1 (Type=notify)
FIRSTBOOT = 'hostname = "pf-qemu"\ndevice_key = "' + "ab" * 32 + '"\n'
WATCH = re.compile(r"pinfactory|pf-qemu|multi-user|Kernel panic|login:|modules-load|"
                   r"insert module|taint|unicam|tc358743|usb0|networkd|dummy_udc",
                   re.IGNORECASE)
# Loaded at boot in qemu as well as dummy_hcd: the capture drivers load against this kernel
# (symbol versions, dependencies), though the virt machine has no device for them to bind.
BOOT_MODULES = ("dummy_hcd", "tc358743", "bcm2835_unicam")
#: systemd's status lines for the UDC's device unit (the udev rule's alias) and the gadget.
CONSOLE_GADGET = re.compile(r"(Found device|Starting|Finished|Started|Failed|Stopp\w+) "
                            r"(sys-subsystem-udc|pinfactory-gadget)")
ANSI = re.compile(r"\x1b(\[[0-9;?]*[A-Za-z]|[A-Za-z])|\r")  # colours, cursor moves, CR
SPINNER = re.compile(r"Job \S+ running")  # systemd's progress line for a job still waiting
MODULE_FAILURE = re.compile(r"Failed to (insert module|start .*modules-load)", re.IGNORECASE)


def boot_files(image: Path, manifest: dict, out: Path) -> tuple[Path, Path, str]:
    """Copy kernel and initrd out of the boot partition; returns them and the root PARTUUID."""
    boot = manifest["partitions"][0]
    spec = f"{image}@@{boot['start_sector'] * 512}"
    names = subprocess.run(["mdir", "-b", "-i", spec, "::"], capture_output=True, text=True,
                           check=True).stdout.split()  # fmt: skip
    kernel = next(n.removeprefix("::/") for n in names if "vmlinuz-" in n)
    initrd = next(n.removeprefix("::/") for n in names if "initrd.img-" in n)
    for n in (kernel, initrd):
        subprocess.run(["mcopy", "-n", "-i", spec, f"::{n}", str(out / n)], check=True)
    return out / kernel, out / initrd, manifest["partitions"][1]["partuuid"]


def _fat(image: Path, manifest: dict) -> str:
    return f"{image}@@{manifest['partitions'][0]['start_sector'] * 512}"


def _root(image: Path, manifest: dict) -> str:
    return f"{image}?offset={manifest['partitions'][1]['start_sector'] * 512}"


def _in_root(image: Path, manifest: dict, path: str) -> bool:
    r = subprocess.run(["debugfs", "-R", f"stat {path}", _root(image, manifest)],
                       capture_output=True, text=True)  # fmt: skip
    return r.returncode == 0 and "Inode:" in r.stdout


def device_tree(image: Path, manifest: dict) -> dict:
    """Merge the image's overlays into its Zero 2 W tree as config.txt orders them; read back."""
    fat = _fat(image, manifest)
    config = subprocess.run(["mtype", "-i", fat, "::config.txt"], capture_output=True,
                            text=True, check=True).stdout  # fmt: skip
    names = [ln.split("=", 1)[1].split(",")[0] for ln in config.splitlines()
             if ln.startswith("dtoverlay=")]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        subprocess.run(["mcopy", "-n", "-i", fat, f"::{ZERO_2_W_DTB}", str(work / "base.dtb")],
                       check=True)  # fmt: skip
        dtbos = []
        for n in names:
            dst = work / f"{n}.dtbo"
            subprocess.run(["mcopy", "-n", "-i", fat, f"::overlays/{n}.dtbo", str(dst)],
                           check=True)  # fmt: skip
            dtbos.append(dst)
        merged = merge(work / "base.dtb", dtbos, work / "merged.dtb")
        tree = inspect_merged(merged)
        dts = subprocess.run(["dtc", "-q", "-I", "dtb", "-O", "dts", str(merged)],
                             capture_output=True, text=True, check=True).stdout  # fmt: skip
    return {"base": ZERO_2_W_DTB, "overlays": names, "ok": tree.ok, **vars(tree),
            "dts_excerpt": dts_excerpt(dts, ("usb@7e980000", "tc358743@f", "csi@7e801000"))}


def dts_excerpt(dts: str, nodes: tuple[str, ...]) -> list[str]:
    """The lines of each named node (to its closing brace) in ``dtc -O dts`` output."""
    lines, out = dts.splitlines(), []
    for i, ln in enumerate(lines):
        if ln.strip().split(" ")[0] in nodes and ln.rstrip().endswith("{"):
            depth = 0
            for node_line in lines[i:]:
                out.append(node_line.replace("\t", "  "))
                depth += node_line.count("{") - node_line.count("}")
                if depth == 0:
                    break
    return out


def kernel_and_python(image: Path, manifest: dict) -> dict:
    """The build's module and import findings, each module and linuxpy looked up in the image."""
    kernel = manifest.get("kernel") or {}
    version, modules = kernel.get("version"), kernel.get("modules") or {}
    in_image = {
        name: rel is not None and _in_root(image, manifest, f"/usr/lib/modules/{version}/{rel}")
        for name, rel in modules.items()
    }
    py = next((k.removeprefix("wheel/linuxpy-").split("-")[0] for k in manifest["files"]
               if k.startswith("wheel/linuxpy-")), None)  # fmt: skip
    site = manifest.get("python_site")
    return {
        "kernel": version,
        "kernel_package": next((f"{k} {v}" for k, v in manifest["packages"].items()
                                if k.startswith("linux-image-") and k[12:13].isdigit()), None),
        "modules": {n: (modules[n] if in_image[n] else None) for n in modules},
        "modules_missing": sorted(n for n, ok in in_image.items() if not ok),
        "modules_built_from_source": kernel.get("built_from_source"),
        "linuxpy_wheel": py,
        "linuxpy_in_image": bool(site)
        and _in_root(image, manifest, f"{site}/linuxpy/__init__.py"),
        "imports_in_rootfs": manifest.get("imports"),
    }


# --- the USB link and the boot config, read out of the image --------------------------------

GADGET_UNIT = "pinfactory-gadget.service"
UDC_DEVICE_UNIT = "sys-subsystem-udc-pinfactory.device"  # the rule's SYSTEMD_ALIAS
UNIT_DIR = "/etc/systemd/system"
WAIT_ONLINE_LINK = "etc/systemd/system/network-online.target.wants/" \
                   "systemd-networkd-wait-online.service"  # fmt: skip


def _debugfs(image: Path, manifest: dict, request: str) -> str:
    r = subprocess.run(["debugfs", "-R", request, _root(image, manifest)], capture_output=True,
                       text=True)  # fmt: skip
    return r.stdout if r.returncode == 0 else ""


def _root_file(image: Path, manifest: dict, path: str) -> str | None:
    """A file's text in the root partition, None where it is not there."""
    path = "/" + path.lstrip("/")
    if not _in_root(image, manifest, path):
        return None
    return _debugfs(image, manifest, f"cat {path}")


def _root_link(image: Path, manifest: dict, path: str) -> str | None:
    """A symlink's target in the root partition (debugfs ``stat``), None where there is none."""
    out = _debugfs(image, manifest, f"stat /{path.lstrip('/')}")
    if "Type: symlink" not in out:
        return None
    m = re.search(r"Fast link dest: \"(.*)\"", out)
    if m:
        return m.group(1)
    return _debugfs(image, manifest, f"cat /{path.lstrip('/')}").strip() or None


def _root_ls(image: Path, manifest: dict, path: str) -> list[str]:
    """Names in a root-partition directory (``ls -p``: /inode/mode/uid/gid/name/size/)."""
    out = _debugfs(image, manifest, f"ls -p /{path.lstrip('/')}")
    names = [ln.split("/")[5] for ln in out.splitlines() if ln.count("/") >= 6]
    return [n for n in names if n not in (".", "..")]


def unit_section(text: str, section: str = "Unit") -> dict[str, list[str]]:
    """A unit file's ``[section]`` as {key: [values, space-split, in order]}."""
    out: dict[str, list[str]] = {}
    current = None
    for raw in text.splitlines():
        ln = raw.strip()
        if not ln or ln[0] in "#;":
            continue
        if ln.startswith("[") and ln.endswith("]"):
            current = ln[1:-1]
            continue
        if current == section and "=" in ln:
            key, value = ln.split("=", 1)
            out.setdefault(key.strip(), []).extend(value.split())
    return out


def usb_link(image: Path, manifest: dict) -> dict:
    """usb0's networkd file and enablement, the udev rule and the gadget unit, from the image."""
    network = _root_file(image, manifest, USB0_NETWORK)
    links = {path: _root_link(image, manifest, path) for path in NETWORKD_LINKS}
    rules_path = "etc/udev/rules.d/90-pinfactory.rules"
    rules = _root_file(image, manifest, rules_path)
    udc_rule = next((ln for ln in (rules or "").splitlines()
                     if 'SUBSYSTEM=="udc"' in ln and not ln.startswith("#")), None)  # fmt: skip
    unit_text = _root_file(image, manifest, f"{UNIT_DIR}/{GADGET_UNIT}")
    unit = unit_section(unit_text or "")
    # Every .wants/.requires directory under /etc/systemd/system that links the gadget in.
    pulled_by = []
    for d in _root_ls(image, manifest, UNIT_DIR):
        if d.endswith((".wants", ".requires")) and GADGET_UNIT in _root_ls(
                image, manifest, f"{UNIT_DIR}/{d}"):  # fmt: skip
            pulled_by.append(f"{d}/{GADGET_UNIT}")
    source_network = (DATA / "network/20-usb0.network").read_text()
    network_ok = network == source_network
    net = unit_section(network or "", "Network")
    # What the link needs, compared with the source tree's file (a later edit elsewhere in the
    # file, after the image was built, does not fail the check; same_as_source says it).
    settings = {s: unit_section(network or "", s) for s in ("Match", "Network", "DHCPServer")}
    source_udc_rule = next(ln for ln in (DATA / "udev/90-pinfactory.rules").read_text()
                           .splitlines() if ln.startswith('SUBSYSTEM=="udc"'))  # fmt: skip
    return {
        "usb0_network": {
            "path": "/" + USB0_NETWORK,
            "present": network is not None,
            "same_as_source": network_ok,
            "settings_as_source": network is not None and settings == {
                s: unit_section(source_network, s) for s in settings},
            "match": unit_section(network or "", "Match").get("Name"),
            "address": net.get("Address"),
            "dhcp_server": net.get("DHCPServer"),
            "dhcp_pool": {k: v for k, v in unit_section(network or "", "DHCPServer").items()
                          if k.startswith("Pool")},
            "content": network,
        },
        "networkd_links": {"/" + k: v for k, v in links.items()},
        "networkd_links_ok": all(links[k] == v for k, v in NETWORKD_LINKS.items())
        and _in_root(image, manifest, "/usr/lib/systemd/system/systemd-networkd.service"),
        "networkd_wait_online_enabled": _root_link(image, manifest, WAIT_ONLINE_LINK) is not None,
        "udev_rule": {
            "path": "/" + rules_path,
            "present": rules is not None,
            "same_as_source": rules is not None
            and rules.encode() == (DATA / "udev/90-pinfactory.rules").read_bytes(),
            "udc_rule": udc_rule,
            "udc_rule_as_source": udc_rule == source_udc_rule,
            "content": rules,
        },
        "gadget_unit": {
            "path": f"{UNIT_DIR}/{GADGET_UNIT}",
            "unit": unit,
            "binds_to_udc": UDC_DEVICE_UNIT in unit.get("BindsTo", []),
            "after_udc": UDC_DEVICE_UNIT in unit.get("After", []),
            "install": unit_section(unit_text or "", "Install"),
            "wants_links": pulled_by,
            "sysinit_wants_it": any(p.startswith("sysinit.target.") for p in pulled_by),
        },
    }


def boot_config_kept(image: Path, manifest: dict) -> dict:
    """raspi-firmware's custom files in the rootfs beside config.txt/cmdline.txt on the FAT
    partition, and the packages on hold in the dpkg status."""
    fat = _fat(image, manifest)

    def fat_text(name: str) -> str:
        return subprocess.run(["mtype", "-i", fat, f"::{name}"], capture_output=True,
                              text=True).stdout  # fmt: skip

    config, cmdline = fat_text("config.txt"), fat_text("cmdline.txt")
    custom = _root_file(image, manifest, RASPI_FIRMWARE_CUSTOM)
    extra = _root_file(image, manifest, RASPI_EXTRA_CMDLINE)
    defaults = _root_file(image, manifest, RASPI_FIRMWARE_DEFAULTS) or ""
    settings = [ln.strip() for ln in (custom or "").splitlines()
                if ln.strip() and not ln.lstrip().startswith("#")]  # fmt: skip
    config_lines = [ln.strip() for ln in config.splitlines()]
    rootpart = next((ln.split("=", 1)[1] for ln in defaults.splitlines()
                     if ln.startswith("ROOTPART=")), None)  # fmt: skip
    status = _root_file(image, manifest, "var/lib/dpkg/status") or ""
    held = dpkg_holds(status)
    return {
        "raspi_firmware_custom": custom,
        "raspi_extra_cmdline": extra,
        "raspi_firmware_rootpart": rootpart,
        "custom_overlays": [ln for ln in settings if ln.startswith("dtoverlay=")],
        "config_txt_overlays": [ln for ln in config_lines if ln.startswith("dtoverlay=")],
        "custom_lines_missing_from_config_txt": [ln for ln in settings if ln not in config_lines],
        "cmdline_txt": cmdline.strip(),
        "cmdline_has_extra": bool(extra) and extra.strip() in cmdline,
        "cmdline_has_rootpart": bool(rootpart) and f"root={rootpart}" in cmdline,
        "held_packages": held,
        "kernel_held": all(p in held for p in KERNEL_HOLD),
        "manifest_held_packages": manifest.get("held_packages"),
    }


def dpkg_holds(status: str) -> list[str]:
    """Packages whose dpkg status stanza says ``Status: hold ...``."""
    held = []
    for stanza in status.split("\n\n"):
        fields = dict(ln.split(": ", 1) for ln in stanza.splitlines() if ": " in ln
                      and not ln.startswith(" "))  # fmt: skip
        if fields.get("Status", "").split(" ")[0] == "hold" and "Package" in fields:
            held.append(fields["Package"])
    return sorted(held)


# --- after boot: a probe on the booted copy -------------------------------------------------

PROBE_NAME = "pinfactory-bench-probe"
PROBE_DONE = f"{PROBE_NAME}: done"
PROBE_OUT = f"{PROBE_NAME}.txt"  # on the FAT partition: no journal, read back with mtype
#: Ordered after the gadget and networkd; wanted by multi-user.target on the booted copy only.
PROBE_UNIT = f"""[Unit]
Description=pinfactory bench probe (bench/image_check.py, on the booted copy only)
After={GADGET_UNIT} systemd-networkd.service pinfactory-firstboot.service
RequiresMountsFor=/boot/firmware

[Service]
Type=oneshot
ExecStart=/bin/sh /boot/firmware/{PROBE_NAME}.sh
TimeoutStartSec=300
"""
#: What the console does not show: the UDC's device unit and the gadget unit's timestamps,
#: udev's properties of the UDC, usb0's address, networkd's journal, and a DHCP client on the
#: host side of the link (the cdc_ncm interface dummy_hcd's host enumerates, in this kernel).
PROBE_SCRIPT = f"""#!/bin/sh
exec >/boot/firmware/{PROBE_OUT} 2>&1
sec() {{ echo "== $1"; }}
sec udc; ls /sys/class/udc
sec udev-udc; for u in /sys/class/udc/*; do udevadm info -q property "$u"; done
sec udc-device-unit
systemctl show -p Id,Names,ActiveState,SysFSPath,Wants,ActiveEnterTimestampMonotonic \\
  {UDC_DEVICE_UNIT}
sec gadget-unit
systemctl show -p ActiveState,Result,WantedBy,BindsTo,InactiveExitTimestampMonotonic \\
  -p ActiveEnterTimestampMonotonic {GADGET_UNIT}
sec device-unit
systemctl show -p ActiveState,Result,NRestarts,InactiveExitTimestampMonotonic \\
  pinfactory-device.service
sec networkd; systemctl show -p ActiveState,ActiveEnterTimestampMonotonic systemd-networkd.service
i=0
while [ $i -lt 60 ] && ! networkctl status usb0 --no-pager -n 0 2>/dev/null | grep -q configured
do sleep 1; i=$((i+1)); done
sec usb0-waited-s; echo $i
sec usb0-addr; ip -4 -o addr show dev usb0
host=
i=0
while [ $i -lt 90 ] && [ -z "$host" ]; do
  for d in /sys/class/net/*; do
    case "$(readlink "$d/device/driver")" in */cdc_ncm) host=${{d##*/}};; esac
  done
  [ -n "$host" ] || sleep 1; i=$((i+1))
done
sec host-iface-waited-s; echo $i
sec host-iface; echo "$host"
if [ -n "$host" ]; then
  mkdir -p /run/systemd/network
  f=/run/systemd/network/10-{PROBE_NAME}-host.network
  printf '[Match]\\nName=%s\\n[Network]\\nDHCP=ipv4\\n' "$host" >"$f"
  printf 'LinkLocalAddressing=no\\nIPv6AcceptRA=no\\n' >>"$f"
  networkctl reload
  i=0
  while [ $i -lt 60 ] && ! ip -4 -o addr show dev "$host" | grep -q inet; do
    sleep 1; i=$((i+1)); done
  sec host-waited-s; echo $i
  sec host-addr; ip -4 -o addr show dev "$host"
fi
sec networkctl-usb0; networkctl status usb0 --no-pager -n 0
sec jobs; systemctl list-jobs --no-pager
sec journal-gadget; journalctl -b -o short-monotonic --no-pager -u {GADGET_UNIT}
sec journal-networkd
journalctl -b -o short-monotonic --no-pager -u systemd-networkd.service
sync
echo "{PROBE_DONE}" >/dev/console
"""


def install_probe(disk: Path, manifest: dict, work: Path) -> None:
    """The probe's unit into the copy's root partition (debugfs -w), its script onto the FAT."""
    unit, script = work / f"{PROBE_NAME}.service", work / f"{PROBE_NAME}.sh"
    unit.write_text(PROBE_UNIT)
    script.write_text(PROBE_SCRIPT)
    unit.chmod(0o644)
    cmds = work / "probe.debugfs"
    cmds.write_text(
        f"cd {UNIT_DIR}\nwrite {unit} {unit.name}\n"
        f"cd {UNIT_DIR}/multi-user.target.wants\nsymlink {unit.name} {UNIT_DIR}/{unit.name}\n"
    )
    subprocess.run(["debugfs", "-w", "-f", str(cmds), _root(disk, manifest)], check=True,
                   capture_output=True)  # fmt: skip
    if not _in_root(disk, manifest, f"{UNIT_DIR}/multi-user.target.wants/{unit.name}"):
        raise RuntimeError("debugfs did not write the probe unit into the copy")
    subprocess.run(["mcopy", "-o", "-i", _fat(disk, manifest), str(script), "::"], check=True)


def parse_probe(text: str) -> dict[str, list[str]]:
    """The probe's ``== section`` blocks as {section: lines}."""
    out: dict[str, list[str]] = {}
    current = None
    for ln in text.splitlines():
        if ln.startswith("== "):
            current = ln[3:].strip()
            out[current] = []
        elif current is not None:
            out[current].append(ln.rstrip())
    return out


def _props(lines: list[str]) -> dict[str, str]:
    return dict(ln.split("=", 1) for ln in lines if "=" in ln)


def _ipv4(lines: list[str]) -> str | None:
    m = re.search(r"inet (\S+)", " ".join(lines))
    return m.group(1) if m else None


def device_unit_name(sysfs: str | None) -> str | None:
    """The device unit systemd names after a sysfs path (``systemd-escape --path``)."""
    if not sysfs:
        return None
    parts = ("".join(c if c.isalnum() or c in ":_." else f"\\x{ord(c):02x}" for c in part)
             for part in sysfs.strip("/").split("/"))  # fmt: skip
    return "-".join(parts) + ".device"


def probe_findings(sections: dict[str, list[str]]) -> dict:
    """What the probe shows: the gadget started after its UDC appeared, usb0 and the lease."""
    dev, gadget = _props(sections.get("udc-device-unit", [])), _props(
        sections.get("gadget-unit", []))
    udev = _props(sections.get("udev-udc", []))
    udc_up = int(dev.get("ActiveEnterTimestampMonotonic") or 0)
    gadget_start = int(gadget.get("InactiveExitTimestampMonotonic") or 0)
    return {
        "udc": " ".join(sections.get("udc", [])) or None,
        "udev_udc": {k: udev.get(k) for k in ("SYSTEMD_WANTS", "SYSTEMD_ALIAS", "CURRENT_TAGS",
                                             "TAGS")},
        "udc_device_unit": dev,
        "gadget_unit": gadget,
        "udc_active_s": round(udc_up / 1e6, 2) if udc_up else None,
        "gadget_started_s": round(gadget_start / 1e6, 2) if gadget_start else None,
        "gadget_started_after_udc": bool(udc_up and gadget_start and gadget_start >= udc_up),
        # SYSTEMD_WANTS on the UDC: its device unit (sysfs name, or the alias) wants the gadget.
        "gadget_wanted_by_udc": bool({UDC_DEVICE_UNIT, device_unit_name(dev.get("SysFSPath"))}
                                     & set(gadget.get("WantedBy", "").split())),
        "jobs_queued": [ln for ln in sections.get("jobs", []) if ".service" in ln
                        or ".target" in ln],  # fmt: skip
        "device_unit": _props(sections.get("device-unit", [])),
        "networkd": _props(sections.get("networkd", [])),
        "usb0_address": _ipv4(sections.get("usb0-addr", [])),
        "host_iface": " ".join(sections.get("host-iface", [])) or None,
        "host_address_by_dhcp": _ipv4(sections.get("host-addr", [])),
        "networkctl_usb0": sections.get("networkctl-usb0", []),
        "journal_gadget": sections.get("journal-gadget", [])[:20],
        "journal_usb0": [ln for ln in sections.get("journal-networkd", []) if "usb0" in ln][:30],
    }


def boot(image: Path, timeout: float, marker: str, probe: bool = True,
         probe_timeout: float = 240.0) -> dict:
    """Boot ``image`` and wait for ``marker`` on the console; with ``probe``, then for the
    probe (up to ``probe_timeout`` more seconds) and read what it wrote."""
    manifest = json.loads(image.with_name(image.name + ".manifest.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        disk = work / "disk.img"
        subprocess.run(["cp", "--sparse=always", str(image), str(disk)], check=True)
        (work / "pinfactory-firstboot.toml").write_text(FIRSTBOOT)
        offset = manifest["partitions"][0]["start_sector"] * 512
        subprocess.run(["mcopy", "-i", f"{disk}@@{offset}",
                        str(work / "pinfactory-firstboot.toml"), "::"], check=True)  # fmt: skip
        if probe:
            install_probe(disk, manifest, work)
        kernel, initrd, partuuid = boot_files(disk, manifest, work)
        # The interface names of the image's cmdline.txt (usb0 stays usb0, as on the Pi).
        ifnames = " ".join(o for o in CMDLINE_EXTRA.split() if o.startswith("net.ifnames"))
        cmd = [
            "qemu-system-aarch64", "-M", "virt", "-cpu", "cortex-a53", "-smp", "2", "-m", "1024",
            "-nographic", "-no-reboot", "-nic", "none", "-kernel", str(kernel),
            "-initrd", str(initrd),
            "-append", f"console=ttyAMA0 root=PARTUUID={partuuid} rw rootwait "
                       f"modules-load={','.join(BOOT_MODULES)} panic=-1 {ifnames}".rstrip(),
            "-drive", f"file={disk},format=raw,if=virtio",
        ]  # fmt: skip
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)  # fmt: skip
        assert proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        seen: list[str] = []
        buf, ready_s, probe_s, pattern = b"", None, None, re.compile(marker)

        def waiting() -> bool:
            elapsed = time.monotonic() - t0
            if ready_s is None:
                return elapsed < timeout
            return probe and probe_s is None and elapsed < ready_s + probe_timeout

        try:
            while waiting() and proc.poll() is None:
                if not sel.select(timeout=1.0):
                    continue
                chunk = proc.stdout.read1(4096)  # type: ignore[attr-defined]
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for raw in lines:
                    line = ANSI.sub("", raw.decode(errors="replace")).strip()
                    if WATCH.search(line):
                        seen.append(f"{time.monotonic() - t0:7.1f}s {line}")
                        print(seen[-1], file=sys.stderr)
                    if ready_s is None and pattern.search(line):
                        ready_s = time.monotonic() - t0
                    if probe_s is None and PROBE_DONE in line:
                        probe_s = time.monotonic() - t0
                # A prompt such as "login:" ends without a newline: look at the partial line too.
                if ready_s is None and pattern.search(buf.decode(errors="replace")):
                    ready_s = time.monotonic() - t0
        finally:
            proc.kill()
            proc.wait()
        after: dict = {}
        if probe:
            text = subprocess.run(["mtype", "-i", _fat(disk, manifest), f"::{PROBE_OUT}"],
                                  capture_output=True, text=True).stdout  # fmt: skip
            after = {"probe_done_s": None if probe_s is None else round(probe_s, 1),
                     "probe": probe_findings(parse_probe(text)) if text else None,
                     "probe_output": text.splitlines()}  # fmt: skip
    return {
        "ready": ready_s is not None,
        "boot_to_ready_s": None if ready_s is None else round(ready_s, 1),
        "waited_s": round(time.monotonic() - t0, 1),
        "marker": marker,
        "boot_modules": list(BOOT_MODULES),
        "boot_modules_failed": [ln for ln in seen if MODULE_FAILURE.search(ln)],
        "console_gadget": [ln for ln in seen if CONSOLE_GADGET.search(ln)],
        "console_usb0": [ln for ln in seen if ("usb0" in ln or "networkd" in ln)
                         and not SPINNER.search(ln) and "audit:" not in ln],  # fmt: skip
        **after,
        "console": seen[-60:],
        "qemu": " ".join(cmd[:6]),
    }


def readout_ok(result: dict) -> dict[str, bool]:
    """The read-out's checks, by name (the exit status needs them all)."""
    link, kept = result["usb_link"], result["boot_config"]
    gadget = link["gadget_unit"]
    return {
        "usb0_network": link["usb0_network"]["settings_as_source"],
        "networkd_enabled": link["networkd_links_ok"],
        "udev_rule": link["udev_rule"]["udc_rule_as_source"],
        "gadget_bound_to_udc": gadget["binds_to_udc"] and gadget["after_udc"],
        "gadget_in_no_wants_dir": not gadget["wants_links"],
        "config_txt_keeps_custom": bool(kept["raspi_firmware_custom"])
        and not kept["custom_lines_missing_from_config_txt"] and bool(kept["custom_overlays"]),
        "cmdline_txt_keeps_extra": kept["cmdline_has_extra"] and kept["cmdline_has_rootpart"],
        "kernel_held": kept["kernel_held"],
    }


def summary_rows(result: dict) -> list[list[object]]:
    """The table printed at the end: one row a finding."""
    link, kept = result["usb_link"], result["boot_config"]
    net, gadget, rule = link["usb0_network"], link["gadget_unit"], link["udev_rule"]
    rows: list[list[object]] = [
        ["build (s)", result.get("build_s", "-")],
        ["usb0 network file", f"{net['path']}: {'present' if net['present'] else 'MISSING'}, "
         f"same as source: {net['same_as_source']} (settings: {net['settings_as_source']}), "
         f"Address={' '.join(net['address'] or [])}, "
         f"DHCPServer={' '.join(net['dhcp_server'] or [])}, "
         f"pool {net['dhcp_pool']}"],
        ["networkd links", f"ok: {link['networkd_links_ok']} ({len(link['networkd_links'])}), "
         f"wait-online enabled: {link['networkd_wait_online_enabled']}"],
        ["udev rule", f"{rule['path']}: {rule['udc_rule'] or 'no udc rule'} (as source: "
         f"{rule['udc_rule_as_source']}; whole file: {rule['same_as_source']})"],
        ["gadget unit [Unit]", f"BindsTo={' '.join(gadget['unit'].get('BindsTo', []))}; "
         f"After={' '.join(gadget['unit'].get('After', []))}"],
        ["gadget wants-links", ", ".join(gadget["wants_links"]) or "none (sysinit.target: no)"],
        ["raspi-firmware-custom overlays", ", ".join(kept["custom_overlays"]) or "none"],
        ["config.txt overlays", ", ".join(kept["config_txt_overlays"]) or "none"],
        ["custom lines missing from config.txt",
         ", ".join(kept["custom_lines_missing_from_config_txt"]) or "none"],
        ["raspi-extra-cmdline in cmdline.txt", f"{kept['cmdline_has_extra']} "
         f"({(kept['raspi_extra_cmdline'] or '').strip()}); root={kept['raspi_firmware_rootpart']}"
         f": {kept['cmdline_has_rootpart']}"],
        ["held packages (dpkg status)", ", ".join(kept["held_packages"]) or "none"],
    ]
    if "ready" in result:
        rows += [["boot to ready (s)", result["boot_to_ready_s"]],
                 ["marker", result["marker"]],
                 ["console: UDC and gadget", " / ".join(
                     re.sub(r"\s+", " ", ln.strip())[:90] for ln in result["console_gadget"][:4])
                  or "-"]]
        pr = result.get("probe")
        if "probe" in result and pr is None:
            rows.append(["probe", "no output on the copy's FAT partition"])
        elif pr is not None:
            rows += [
                ["probe done (s)", result.get("probe_done_s")],
                ["UDC", f"{pr['udc']} (udev SYSTEMD_WANTS={pr['udev_udc'].get('SYSTEMD_WANTS')})"],
                ["UDC device unit active (s)", pr["udc_active_s"]],
                ["gadget unit started (s)", f"{pr['gadget_started_s']} (after UDC: "
                 f"{pr['gadget_started_after_udc']}, wanted by UDC: {pr['gadget_wanted_by_udc']},"
                 f" {pr['gadget_unit'].get('ActiveState')}/{pr['gadget_unit'].get('Result')})"],
                ["usb0 address", pr["usb0_address"]],
                ["host side by DHCP", f"{pr['host_iface']}: {pr['host_address_by_dhcp']}"],
                ["networkd usb0 (journal)", " / ".join(
                    ln.split(": ", 1)[-1] for ln in pr["journal_usb0"][:4]) or "-"],
                ["pinfactory-device.service (at the probe)",
                 f"{pr['device_unit'].get('ActiveState')}/{pr['device_unit'].get('Result')}, "
                 f"restarts {pr['device_unit'].get('NRestarts')}; jobs queued: "
                 + (", ".join(" ".join(j.split()[1:3]) for j in pr["jobs_queued"]) or "none")],
            ]
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--image", help="existing image (default: build one into build/)")
    p.add_argument("--timeout", type=float, default=900.0, help="boot timeout in seconds")
    p.add_argument("--marker", default=MARKER, help="console regex that means ready")
    p.add_argument("--no-boot", action="store_true", help="check the image's files only")
    p.add_argument("--no-probe", action="store_true",
                   help="boot the copy as built, without the probe unit")  # fmt: skip
    p.add_argument("--probe-timeout", type=float, default=240.0,
                   help="seconds to wait for the probe after the marker")  # fmt: skip
    args = p.parse_args()
    if shutil.which("qemu-system-aarch64") is None and not args.no_boot:
        print("qemu-system-aarch64 missing: apt-get install qemu-system-arm", file=sys.stderr)
        return 2
    result: dict = {}
    if args.image:
        image = Path(args.image)
    else:
        from firmware.image import build_image

        t0 = time.monotonic()
        image = build_image("build/pinfactory.img")
        result["build_s"] = round(time.monotonic() - t0, 1)
    manifest = json.loads(image.with_name(image.name + ".manifest.json").read_text())
    result["build_timings_s"] = manifest.get("timings_s")
    result["image_bytes"] = manifest["image"]["size"]
    result["device_tree"] = device_tree(image, manifest)
    result.update(kernel_and_python(image, manifest))
    result["usb_link"] = usb_link(image, manifest)
    result["boot_config"] = boot_config_kept(image, manifest)
    result["readout_ok"] = readout_ok(result)
    imports = result["imports_in_rootfs"] or {}
    files_ok = (result["device_tree"]["ok"] and not result["modules_missing"]
                and result["linuxpy_in_image"] and imports
                and all(v == "ok" for v in imports.values())
                and all(result["readout_ok"].values()))  # fmt: skip
    if not args.no_boot:
        result.update(boot(image, args.timeout, args.marker, probe=not args.no_probe,
                           probe_timeout=args.probe_timeout))  # fmt: skip
    print(table(["image check", "found"], summary_rows(result)))
    print(write_result("image_check", result))
    booted = result.get("ready", True) and not result.get("boot_modules_failed")
    pr = result.get("probe")
    if not args.no_boot and not args.no_probe:
        booted = booted and bool(pr) and pr["gadget_started_after_udc"] and bool(
            pr["usb0_address"])
    return 0 if files_ok and booted else 1


if __name__ == "__main__":
    sys.exit(main())
