"""The composite gadget against the real kernel: configfs, f_hid and f_ncm bound to dummy_hcd,
and the same kernel's usbhid, hid-generic, evdev and cdc_ncm on the host side.

What each test reads was measured in the guest by tests/kernel/guest_gadget.py.
"""

from __future__ import annotations

CHECK = "gadget"
PRODUCT = "pinfactory pinfactory edge device"  # usbhid's name: manufacturer and product


def test_firmware_setup_binds_the_gadget_and_the_host_sees_three_hid_devices(check_results):
    r = check_results
    assert r["setup"][0] == 0, r["setup"]
    assert r["udc_bound"] == "dummy_udc.0"
    assert r["input_devices"] == [PRODUCT] * 3


def test_keys_arrive_key_for_key_as_the_host_kernel_decodes_them(check_results):
    r = check_results
    assert r["hid_key_writer_sent"] == r["hid_key_reports_sent"] == 22
    assert r["evdev_key_events"] == r["expected_key_events"]


def test_absolute_pointer_positions_arrive_unchanged(check_results):
    r = check_results
    expected = []
    last = (0, 0)  # an axis starts at 0 (input_register_device), so (0, 0) sends nothing
    for x, y in r["abs_points_sent"]:
        # evdev reports an axis only when its value changed
        expected += [[3, 0, x]] if x != last[0] else []
        expected += [[3, 1, y]] if y != last[1] else []
        last = (x, y)
    assert r["evdev_abs_events"] == expected


def test_led_reports_written_by_the_host_reach_the_device_and_never_block_it(check_results):
    r = check_results
    assert r["leds_read"][0] is True  # num lock, the last write
    assert r["led_writes_s"] < 5.0  # 41 writes, 10 ms apart: none blocked


def test_the_ncm_function_carries_tcp_between_namespaces(check_results):
    r = check_results
    assert r["ncm_peer"] == "192.168.7.2" and r["ncm_round_trips"] == 200
    assert 0 < r["ncm_rtt_ms_median"] < 100


def test_teardown_rebind_and_a_changed_config_on_real_configfs(check_results):
    r = check_results
    assert r["teardown"][0] == 0 and r["configfs_after_teardown"] == []
    assert r["setup_changed"][0] == 0
    assert r["input_devices_changed"] == [PRODUCT] * 2
    assert r["rebind"][0] == 0 and r["input_devices_rebound"] == [PRODUCT] * 2
    assert r["functions_changed"] == ["hid.usb0", "hid.usb1", "ncm.usb0"]
    assert r["teardown_changed"][0] == 0
