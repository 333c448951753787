"""First-boot config: parsing, validation, and what it writes into a root directory."""

import hashlib
import stat

import pytest

from firmware import firstboot
from firmware.firstboot import FirstBootConfig, WifiConfig, config_from_mapping, load_config

KEY = "00112233445566778899aabbccddeeff"


def test_example_file_is_valid():
    from firmware.image import DATA

    config = load_config(DATA / "pinfactory-firstboot.example.toml")
    assert config.hostname == "pinfactory-01" and len(config.device_key) == 32
    assert config.wifi.country == "GB"


@pytest.mark.parametrize(
    "doc, match",
    [
        ({}, "hostname: missing; expected a host name of 1..63"),
        ({"hostname": "Bad_Name"}, "hostname = 'Bad_Name': expected a host name of 1..63"),
        ({"hostname": "-x"}, "hostname = '-x'"),
        ({"hostname": "a" * 64}, "a host name of 1..63 a-z"),
        ({"hostname": "ok", "device_key": "zz"},
         r"device_key = \(not shown\): expected an even number of hex digits"),
        ({"hostname": "ok", "device_key": "00" * 8}, "device_key is 8 bytes, must be 16..64"),
        ({"hostname": "ok", "wifi": {"ssid": "x"}}, r"\[wifi\] psk: missing; expected a string"),
        ({"hostname": "ok", "wifi": {"ssid": "x", "psk": "short", "country": "GB"}}, "wifi.psk"),
        ({"hostname": "ok", "wifi": {"ssid": "", "psk": "longenough", "country": "GB"}}, "ssid"),
        (
            {"hostname": "ok", "wifi": {"ssid": "x", "psk": "longenough", "country": "gb"}},
            r"\[wifi\] country = 'gb': expected an ISO 3166 country code",
        ),
        ({"hostname": "ok", "extra": 1}, r"extra: unknown key; known: hostname, device_key, wifi"),
    ],
)
def test_bad_config_is_refused(doc, match):
    with pytest.raises(ValueError, match=match):
        config_from_mapping(doc)


def test_psk_is_the_802_11i_pbkdf2():
    wifi = WifiConfig(ssid="IEEE", psk="password", country="US")
    # IEEE 802.11i-2004 Annex H.4 test vector.
    assert wifi.psk_hex() == "f42c6fc52df0ebef9ebb4b90b38a5f902e83fe1b135a70e23aed762e9710a12e"
    hexpsk = "AB" * 32
    assert WifiConfig(ssid="x", psk=hexpsk, country="US").psk_hex() == hexpsk.lower()


def test_apply_writes_hostname_key_and_wifi(tmp_path):
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc/hosts").write_text("127.0.0.1\tlocalhost\n127.0.1.1\told\n")
    config = FirstBootConfig(
        "pf-07", bytes.fromhex(KEY), WifiConfig("lab net", "passphrase1", "DE")
    )
    written = firstboot.apply(config, tmp_path)
    assert (tmp_path / "etc/hostname").read_text() == "pf-07\n"
    assert (tmp_path / "etc/hosts").read_text() == "127.0.0.1\tlocalhost\n127.0.1.1\tpf-07\n"
    key = tmp_path / firstboot.DEVICE_KEY_PATH
    assert key.read_text() == KEY + "\n" and stat.S_IMODE(key.stat().st_mode) == 0o600
    wpa = (tmp_path / firstboot.WPA_CONF_PATH).read_text()
    psk = hashlib.pbkdf2_hmac("sha1", b"passphrase1", b"lab net", 4096, 32).hex()
    assert f"psk={psk}" in wpa and "passphrase1" not in wpa
    assert f"ssid={b'lab net'.hex()}" in wpa and "country=DE" in wpa
    assert (tmp_path / firstboot.WPA_WANTS).readlink().as_posix() == "/" + firstboot.WPA_UNIT
    assert set(written) >= {firstboot.WPA_CONF_PATH, firstboot.NETWORKD_PATH}


def test_main_applies_then_deletes_the_file(tmp_path):
    cfg = tmp_path / "pinfactory-firstboot.toml"
    cfg.write_text(f'hostname = "pf-01"\ndevice_key = "{KEY}"\n')
    root = tmp_path / "root"
    assert firstboot.main(["--config", str(cfg), "--root", str(root)]) == 0
    assert not cfg.exists() and (root / "etc/hostname").read_text() == "pf-01\n"
    assert not (root / firstboot.WPA_CONF_PATH).exists()
    cfg.write_text('hostname = "BAD"\n')
    assert firstboot.main(["--config", str(cfg), "--root", str(root)]) == 1
    assert cfg.exists() and (root / "etc/hostname").read_text() == "pf-01\n"
