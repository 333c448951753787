"""The device runtime is not root and runs sandboxed (issue 27, finding 6: it ran as root with
no systemd sandboxing): its own user with only the groups it needs, the HID nodes given to
that user's group by udev, and the unit's sandbox, checked by systemd itself where it is
installed (`systemd-analyze verify` and `systemd-analyze security --offline=yes`)."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from firmware import image

DATA = image.DATA
UNIT = DATA / "systemd" / "pinfactory-device.service"
#: systemd-analyze security's overall exposure (0-10) the unit must stay under; it was 9.6
#: (UNSAFE) as root without a sandbox, and is 1.8 with it
MAX_EXPOSURE = 2.5


def _section(name: str) -> dict[str, list[str]]:
    """A section of the unit: each key's values in order (a key may repeat)."""
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        elif section == name and "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            out.setdefault(key, []).append(value)
    return out


def _service() -> dict[str, list[str]]:
    """The [Service] section."""
    return _section("Service")


def test_the_runtime_runs_as_its_own_user_with_only_its_groups():
    s = _service()
    assert s["User"] == ["pinfactory"] and s["Group"] == ["pinfactory"]
    assert s["SupplementaryGroups"] == ["video render"]
    conf = (DATA / "sysusers.d/pinfactory.conf").read_text()
    rules = [ln.split() for ln in conf.splitlines() if ln.strip() and not ln.startswith("#")]
    assert rules[0][:2] == ["u", "pinfactory"]
    assert sorted(r[2] for r in rules if r[0] == "m") == ["render", "video"]


def test_the_unit_has_the_sandbox():
    s = _service()
    expected = {
        "NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes",
        "PrivateTmp": "yes", "CapabilityBoundingSet": "", "AmbientCapabilities": "",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6 AF_NETLINK AF_CAN",
        "ProtectKernelModules": "yes", "ProtectKernelTunables": "yes", "RestrictSUIDSGID": "yes",
        "DevicePolicy": "closed", "PrivateDevices": "no", "StateDirectory": "pinfactory",
    }
    for key, value in expected.items():
        assert s.get(key) == [value], key
    assert sorted(s["DeviceAllow"]) == ["char-drm rw", "char-hidg rw", "char-video4linux rw"]
    assert s["ReadWritePaths"] == ["-/var/lib/pinfactory -/run/pinfactory"]
    # the release after a crash still runs in the unit (same user, same device ACL: hidg rw)
    assert "device.hid.release" in s["ExecStopPost"][0]
    # the only privileged step is handing the device key to the user, never following a link
    assert [c for c in s["ExecStartPre"] if c.startswith("+")] == [
        "+-/bin/chown -h pinfactory:pinfactory /etc/pinfactory/device.key"]
    assert "PrivateDevices=no" in UNIT.read_text() and "# PrivateDevices=yes would hide" in \
        UNIT.read_text()


def test_udev_gives_the_hid_nodes_to_the_runtime_s_group():
    lines = [ln for ln in (DATA / "udev/90-pinfactory.rules").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    hid = [ln for ln in lines if 'SUBSYSTEM=="hidg"' in ln and "GROUP=" in ln]
    # the last GROUP assignment wins in udev: the catch-all pinfactory rule comes last
    assert 'GROUP="pinfactory"' in hid[-1] and 'KERNEL=="hidg[0-9]*"' in hid[-1]
    assert 'MODE="0660"' in hid[-1]
    assert sum('SUBSYSTEM=="udc"' in ln for ln in lines) == 1  # the gadget's rule is kept


def test_the_overlay_carries_the_user():
    entries = {e.path: e for e in image.overlay_entries()}
    assert entries[image.SYSUSERS_CONF].data == (DATA / "sysusers.d/pinfactory.conf").read_bytes()


@pytest.mark.skipif(not shutil.which("systemd-sysusers"), reason="needs systemd-sysusers")
def test_sysusers_creates_the_user_in_a_root(tmp_path):
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc/passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (tmp_path / "etc/group").write_text("root:x:0:\nvideo:x:44:\nrender:x:105:\n")
    subprocess.run(["systemd-sysusers", f"--root={tmp_path}",
                    str(DATA / "sysusers.d/pinfactory.conf")], check=True, capture_output=True)
    passwd = (tmp_path / "etc/passwd").read_text()
    (user,) = [ln for ln in passwd.splitlines() if ln.startswith("pinfactory:")]
    fields = user.split(":")
    assert 0 < int(fields[2]) < 1000 and fields[6].endswith("nologin")  # a system user
    groups = (tmp_path / "etc/group").read_text()
    assert re.search(r"^video:x:44:pinfactory$", groups, re.M)
    assert re.search(r"^render:x:105:pinfactory$", groups, re.M)
    assert re.search(r"^pinfactory:x:\d+:$", groups, re.M)


@pytest.mark.skipif(not shutil.which("systemd-analyze"), reason="needs systemd-analyze")
def test_systemd_verifies_the_unit():
    done = subprocess.run(["systemd-analyze", "verify", str(UNIT)], capture_output=True,
                          text=True)
    lines = [ln for ln in (done.stdout + done.stderr).splitlines() if ln.strip()
             and "/usr/local/bin/pinfactory is not executable" not in ln]  # not installed here
    assert lines == [], lines


def _security(path) -> subprocess.CompletedProcess:
    return subprocess.run(["systemd-analyze", "security", "--offline=yes", str(path)],
                          capture_output=True, text=True, cwd=path.parent)


@pytest.mark.skipif(not shutil.which("systemd-analyze"), reason="needs systemd-analyze")
def test_systemd_rates_the_unit_s_exposure_low(tmp_path):
    probe = _security(UNIT)
    if "--offline" in probe.stderr or "unrecognized option" in probe.stderr:
        pytest.skip("this systemd-analyze has no --offline (systemd < 250)")
    found = re.search(r"Overall exposure level for \S+: (\d+\.\d)", probe.stdout)
    assert found, probe.stdout[-500:] + probe.stderr
    assert float(found.group(1)) <= MAX_EXPOSURE, probe.stdout
    # the threshold is in tenths of the exposure: what an image check can gate on
    gate = subprocess.run(["systemd-analyze", "security", "--offline=yes",
                           f"--threshold={int(MAX_EXPOSURE * 10)}", str(UNIT)],
                          capture_output=True, text=True)
    assert gate.returncode == 0, gate.stdout[-300:]


def test_the_runtime_does_not_wait_for_network_online():
    """The runtime reconnects by itself; waiting for network-online.target held its first start
    behind systemd-networkd-wait-online, whose timeout a usb0-only card always runs into."""
    unit = {key: " ".join(values).split() for key, values in _section("Unit").items()}
    assert "network-online.target" not in unit.get("After", []) + unit.get("Wants", [])
    assert "pinfactory-gadget.service" in unit["After"] and "network.target" in unit["After"]


# journald.conf(5) of systemd 252 (Debian bookworm), [Journal] section: the keys used here.
JOURNALD_KEYS = {"Storage", "RuntimeMaxUse", "RuntimeMaxFileSize", "RuntimeKeepFree",
                 "RateLimitIntervalSec", "RateLimitBurst", "ForwardToSyslog"}


def _size(text: str) -> int:
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    return int(text[:-1]) * units[text[-1]] if text[-1] in units else int(text)


def test_the_journal_stays_in_ram_and_capped():
    import configparser

    entries = {e.path: e for e in image.overlay_entries()}
    conf = configparser.ConfigParser(interpolation=None)
    conf.optionxform = str  # journald's keys are case-sensitive
    conf.read_string(entries[image.JOURNALD_CONF].data.decode())
    journal = dict(conf["Journal"])
    assert set(journal) <= JOURNALD_KEYS
    assert journal["Storage"] == "volatile"  # nothing written to the card
    assert _size(journal["RuntimeMaxUse"]) <= 16 << 20  # of the Pi Zero 2 W's 512 MB
    assert _size(journal["RuntimeMaxFileSize"]) < _size(journal["RuntimeMaxUse"])
    assert image.JOURNALD_CONF.startswith("etc/systemd/journald.conf.d/")
