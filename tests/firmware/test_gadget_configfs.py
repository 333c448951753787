"""The configfs stand-in applies the kernel's usb_gadget rules, error for error."""

import errno

import pytest

from firmware.configfs import (
    CONFIG_ATTRS,
    FUNCTION_ATTRS,
    GADGET_ATTRS,
    GADGET_GROUPS,
    OsConfigFs,
    StandInConfigFs,
)

G = "usb_gadget/g"
UDC = "3f980000.usb"


@pytest.fixture
def fs(tmp_path):
    return StandInConfigFs(tmp_path, udcs=[UDC, "fe980000.usb"])


def raises(code, fn, *args):
    with pytest.raises(OSError) as e:
        fn(*args)
    assert e.value.errno == code, f"{e.value} is not {errno.errorcode[code]}"
    return e.value


def build(fs, name=G, functions=("hid.usb0",)):
    """A minimal gadget: one config, the given functions linked into it."""
    fs.mkdir(name)
    fs.mkdir(f"{name}/configs/c.1")
    for f in functions:
        fs.mkdir(f"{name}/functions/{f}")
        fs.symlink(f"{name}/functions/{f}", f"{name}/configs/c.1/{f}")


def test_mkdir_makes_attributes_and_default_groups(fs):
    fs.mkdir(G)
    names = fs.listdir(G)
    assert {n for n in names if not fs.is_dir(f"{G}/{n}")} == set(GADGET_ATTRS)
    assert {n for n in names if fs.is_dir(f"{G}/{n}")} == set(GADGET_GROUPS)
    assert fs.read(f"{G}/UDC") == b"\n"
    fs.mkdir(f"{G}/configs/c.1")
    assert set(fs.listdir(f"{G}/configs/c.1")) == set(CONFIG_ATTRS) | {"strings"}
    fs.mkdir(f"{G}/functions/hid.usb0")
    assert fs.listdir(f"{G}/functions/hid.usb0") == sorted(FUNCTION_ATTRS["hid"])
    fs.mkdir(f"{G}/functions/ncm.usb0")
    assert fs.is_dir(f"{G}/functions/ncm.usb0/os_desc/interface.ncm")
    fs.mkdir(f"{G}/strings/0x409")
    assert fs.listdir(f"{G}/strings/0x409") == ["manufacturer", "product", "serialnumber"]


@pytest.mark.parametrize(
    "path,code",
    [
        (G, errno.EEXIST),
        (f"{G}/functions/joystick.usb0", errno.ENOENT),  # no such function module
        (f"{G}/functions/hid", errno.EINVAL),
        (f"{G}/configs/c", errno.EINVAL),
        (f"{G}/configs/c.0", errno.EINVAL),
        (f"{G}/strings/en", errno.EINVAL),
        (f"{G}/functions/hid.usb0/sub", errno.EPERM),
        (f"{G}/os_desc/x", errno.EPERM),
        (f"{G}/nowhere/x", errno.ENOENT),
    ],
)
def test_mkdir_refusals(fs, path, code):
    build(fs)
    before = fs.snapshot()
    raises(code, fs.mkdir, path)
    assert fs.snapshot() == before


def test_unbinding_an_unbound_gadget_is_enodev(fs):
    build(fs)
    raises(errno.ENODEV, fs.write, f"{G}/UDC", b"\n")
    raises(errno.ENODEV, fs.write, f"{G}/UDC", b"")
    fs.write(f"{G}/UDC", f"{UDC}\n".encode())
    assert fs.read(f"{G}/UDC") == f"{UDC}\n".encode()
    fs.write(f"{G}/UDC", b"none")
    assert fs.read(f"{G}/UDC") == b"\n"


def test_binding_needs_a_config_with_a_function_and_a_free_udc(fs):
    fs.mkdir(G)
    assert "no config" in str(raises(errno.EBUSY, fs.write, f"{G}/UDC", UDC.encode()))
    fs.mkdir(f"{G}/configs/c.1")
    assert "no function" in str(raises(errno.EBUSY, fs.write, f"{G}/UDC", UDC.encode()))
    fs.mkdir(f"{G}/functions/hid.usb0")
    fs.symlink(f"{G}/functions/hid.usb0", f"{G}/configs/c.1/hid.usb0")
    raises(errno.EBUSY, fs.write, f"{G}/UDC", b"nope.usb\n")
    fs.write(f"{G}/UDC", UDC.encode())
    raises(errno.EBUSY, fs.write, f"{G}/UDC", b"fe980000.usb\n")  # already bound
    build(fs, "usb_gadget/other")
    assert "in use by 'g'" in str(raises(errno.EBUSY, fs.write, "usb_gadget/other/UDC",
                                         UDC.encode()))  # fmt: skip
    assert fs.read("usb_gadget/other/UDC") == b"\n"


def test_rmdir_refuses_what_still_holds_links_or_children(fs):
    build(fs)
    fs.mkdir(f"{G}/configs/c.1/strings/0x409")
    raises(errno.ENOTEMPTY, fs.rmdir, f"{G}/configs/c.1")  # links and a strings dir
    raises(errno.EBUSY, fs.rmdir, f"{G}/functions/hid.usb0")  # c.1 links to it
    raises(errno.ENOTEMPTY, fs.rmdir, G)
    raises(errno.EPERM, fs.rmdir, f"{G}/configs/c.1/strings")  # a default group
    raises(errno.EPERM, fs.rmdir, f"{G}/functions")
    raises(errno.EPERM, fs.rmdir, "usb_gadget")
    raises(errno.ENOENT, fs.rmdir, f"{G}/functions/hid.usb9")
    fs.unlink(f"{G}/configs/c.1/hid.usb0")
    raises(errno.ENOTEMPTY, fs.rmdir, f"{G}/configs/c.1")  # the strings dir is still there
    fs.rmdir(f"{G}/configs/c.1/strings/0x409")
    fs.rmdir(f"{G}/configs/c.1")
    fs.rmdir(f"{G}/functions/hid.usb0")  # unlinked now
    fs.rmdir(G)  # attribute files and default groups go with it
    assert fs.snapshot() == {"usb_gadget": None}


def test_os_desc_link_pins_its_config(fs):
    build(fs)
    fs.symlink(f"{G}/configs/c.1", f"{G}/os_desc/c.1")
    fs.unlink(f"{G}/configs/c.1/hid.usb0")
    raises(errno.EBUSY, fs.rmdir, f"{G}/configs/c.1")
    fs.unlink(f"{G}/os_desc/c.1")
    fs.rmdir(f"{G}/configs/c.1")


def test_attributes_cannot_be_made_or_unlinked_and_lock_once_linked(fs):
    fs.mkdir(G)
    fs.mkdir(f"{G}/functions/hid.usb0")
    fs.write(f"{G}/functions/hid.usb0/report_length", b"8\n")
    raises(errno.ENOENT, fs.write, f"{G}/functions/hid.usb0/colour", b"red\n")
    raises(errno.EPERM, fs.unlink, f"{G}/functions/hid.usb0/report_length")
    raises(errno.EISDIR, fs.unlink, f"{G}/functions/hid.usb0")
    fs.mkdir(f"{G}/configs/c.1")
    fs.symlink(f"{G}/functions/hid.usb0", f"{G}/configs/c.1/hid.usb0")
    raises(errno.EBUSY, fs.write, f"{G}/functions/hid.usb0/report_length", b"16\n")
    assert fs.read(f"{G}/functions/hid.usb0/report_length") == b"8\n"


def test_links_only_from_a_config_to_its_gadgets_functions_once(fs):
    build(fs)
    build(fs, "usb_gadget/other")
    fn = f"{G}/functions/hid.usb0"
    raises(errno.EEXIST, fs.symlink, fn, f"{G}/configs/c.1/again")
    raises(errno.EEXIST, fs.symlink, fn, f"{G}/configs/c.1/hid.usb0")
    raises(errno.EPERM, fs.symlink, fn, f"{G}/functions/hid.usb0/link")
    raises(errno.EPERM, fs.symlink, "usb_gadget/other/functions/hid.usb0", f"{G}/configs/c.1/x")
    raises(errno.ENOENT, fs.symlink, f"{G}/functions/hid.usb7", f"{G}/configs/c.1/hid.usb7")


def test_unlinking_a_function_of_a_bound_gadget_unbinds_it(fs):
    build(fs, functions=("hid.usb0", "hid.usb1"))
    fs.write(f"{G}/UDC", UDC.encode())
    fs.unlink(f"{G}/configs/c.1/hid.usb1")
    assert fs.read(f"{G}/UDC") == b"\n"
    assert fs.listdir(f"{G}/configs/c.1") == ["MaxPower", "bmAttributes", "hid.usb0", "strings"]


def test_kernel_links_are_read_back_relative_to_the_root(tmp_path):
    # configfs reports link targets relative to the link (../../../../usb_gadget/...).
    real = OsConfigFs(tmp_path)
    (tmp_path / G / "functions/hid.usb0").mkdir(parents=True)
    (tmp_path / G / "configs/c.1").mkdir(parents=True)
    (tmp_path / G / "configs/c.1/hid.usb0").symlink_to("../../../../" + G + "/functions/hid.usb0")
    assert real.readlink(f"{G}/configs/c.1/hid.usb0") == f"{G}/functions/hid.usb0"
    assert real.is_link(f"{G}/configs/c.1/hid.usb0")
    assert not real.is_dir(f"{G}/configs/c.1/hid.usb0")


def test_os_desc_takes_one_config_of_its_own_gadget(fs):
    # configfs.c os_desc_link: EINVAL for a config not in this gadget, EBUSY once one is set
    build(fs)
    build(fs, "usb_gadget/other")
    fs.mkdir(f"{G}/configs/c.2")
    raises(errno.EINVAL, fs.symlink, "usb_gadget/other/configs/c.1", f"{G}/os_desc/c.1")
    fs.symlink(f"{G}/configs/c.1", f"{G}/os_desc/c.1")
    raises(errno.EBUSY, fs.symlink, f"{G}/configs/c.2", f"{G}/os_desc/c.2")
    raises(errno.EPERM, fs.symlink, f"{G}/functions/hid.usb0", f"{G}/os_desc/hid.usb0")


@pytest.mark.parametrize(
    "attr,data,reads,code",
    [
        # os_desc_use_store: kstrtobool; show "%d\n"
        ("use", b"1\n", b"1\n", None),
        ("use", b"on\n", b"1\n", None),
        ("use", b"N\n", b"0\n", None),
        ("use", b"2\n", None, errno.EINVAL),
        # os_desc_b_vendor_code_store: kstrtou8(page, 0); show "0x%02x\n"
        ("b_vendor_code", b"0xCD\n", b"0xcd\n", None),
        ("b_vendor_code", b"205\n", b"0xcd\n", None),
        ("b_vendor_code", b"256\n", None, errno.ERANGE),
        ("b_vendor_code", b"cd\n", None, errno.EINVAL),
        # os_desc_qw_sign_store: at most OS_STRING_QW_SIGN_LEN / 2 = 7 characters
        ("qw_sign", b"MSFT100\n", b"MSFT100\n", None),
        ("qw_sign", b"MSFT1000", b"MSFT100\n", None),
        ("qw_sign", b"MS\n", b"MS\n", None),
    ],
)
def test_os_desc_attributes_store_as_the_kernel_does(fs, attr, data, reads, code):
    fs.mkdir(G)
    before = fs.read(f"{G}/os_desc/{attr}")
    if code is not None:
        raises(code, fs.write, f"{G}/os_desc/{attr}", data)
        assert fs.read(f"{G}/os_desc/{attr}") == before
    else:
        fs.write(f"{G}/os_desc/{attr}", data)
        assert fs.read(f"{G}/os_desc/{attr}") == reads


def test_ncm_compatible_id_is_8_bytes_copied_over_the_old(fs):
    # interf_grp_compatible_id_store: l = min(8, len), a trailing newline dropped, memcpy
    fs.mkdir(G)
    fs.mkdir(f"{G}/functions/ncm.usb0")
    d = f"{G}/functions/ncm.usb0/os_desc/interface.ncm"
    assert fs.listdir(d) == ["compatible_id", "sub_compatible_id"]
    assert fs.read(f"{d}/compatible_id") == b"\x00" * 8
    fs.write(f"{d}/compatible_id", b"WINNCM\n")
    assert fs.read(f"{d}/compatible_id") == b"WINNCM\x00\x00"
    fs.write(f"{d}/compatible_id", b"RNDIS\n")  # the kernel leaves the old tail in place
    assert fs.read(f"{d}/compatible_id") == b"RNDISM\x00\x00"
    fs.write(f"{d}/sub_compatible_id", b"123456789\n")
    assert fs.read(f"{d}/sub_compatible_id") == b"12345678"
