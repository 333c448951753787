"""Teardown, rebind and setup recover the gadget from every state, on the configfs stand-in."""

import logging

import pytest

from device.usb.identity import GadgetConfig, GadgetConfigError
from firmware import gadget
from firmware.configfs import StandInConfigFs

UDC = "3f980000.usb"
CONFIG = GadgetConfig(serial="PF-0042")
KBD_NCM = GadgetConfig(serial="PF-0042", functions=("keyboard", "ncm"))
KBD_MOUSE = GadgetConfig(serial="PF-0042", functions=("keyboard", "abs-mouse"))
OPS = gadget.plan(CONFIG, UDC)
#: Operations that change the tree (the implicit ones only check a default group is there).
CHANGES = [op for op in OPS if not (isinstance(op, gadget.MkDir) and op.implicit)]
EMPTY = {"usb_gadget": None}
G = "usb_gadget/pinfactory"


@pytest.fixture
def udc_dir(tmp_path):
    (tmp_path / "udc" / UDC).mkdir(parents=True)
    return tmp_path / "udc"


@pytest.fixture
def fs(tmp_path):
    return StandInConfigFs(tmp_path / "configfs", udcs=[UDC])


@pytest.fixture
def fresh(tmp_path, udc_dir):
    """The tree a clean setup of a config gives, to compare a recovered tree with."""

    def tree(config):
        other = StandInConfigFs(tmp_path / f"fresh-{len(config.functions)}-{config.functions}",
                                udcs=[UDC])  # fmt: skip
        gadget.setup(config, udc_dir=udc_dir, fs=other)
        return other.snapshot()

    return tree


def half_built(fs, steps):
    """setup killed after ``steps`` operations: nothing rolled back."""
    for op in OPS[:steps]:
        gadget.apply(fs, op)


class Recording(StandInConfigFs):
    """Counts the operations that change the tree; can fail the n-th one."""

    def __init__(self, root, fail_at=None):
        super().__init__(root, udcs=[UDC])
        self.calls, self.fail_at = [], fail_at

    def _record(self, what):
        self.calls.append(what)
        if self.fail_at is not None and len(self.calls) == self.fail_at:
            raise OSError(5, f"injected failure at {what}")

    def mkdir(self, path):
        self._record(("mkdir", path))
        super().mkdir(path)

    def write(self, path, data):
        self._record(("write", path, data))
        super().write(path, data)

    def symlink(self, target, path):
        self._record(("symlink", path))
        super().symlink(target, path)


def test_teardown_of_an_unbound_gadget(fs, udc_dir):
    gadget.setup(CONFIG, udc_dir=udc_dir, fs=fs)
    fs.write(f"{G}/UDC", b"\n")  # the host went away and it was unbound
    steps = gadget.teardown(CONFIG, fs=fs)
    assert isinstance(steps[0], gadget.Unbind) and len(steps) == 14  # os_desc link too
    assert fs.snapshot() == EMPTY


def test_teardown_of_a_bound_gadget_and_twice(fs, udc_dir):
    gadget.setup(CONFIG, udc_dir=udc_dir, fs=fs)
    assert fs.read(f"{G}/UDC") == f"{UDC}\n".encode()
    assert len(gadget.teardown(CONFIG, fs=fs)) == 14  # with the os_desc link
    assert fs.snapshot() == EMPTY
    assert gadget.teardown(CONFIG, fs=fs) == []  # idempotent: nothing there, nothing done
    assert fs.snapshot() == EMPTY


@pytest.mark.parametrize("steps", range(len(OPS) + 1))
def test_teardown_of_a_half_built_gadget(fs, steps):
    half_built(fs, steps)
    gadget.teardown(CONFIG, fs=fs)
    assert fs.snapshot() == EMPTY
    gadget.teardown(CONFIG, fs=fs)
    assert fs.snapshot() == EMPTY


@pytest.mark.parametrize("steps", range(len(OPS) + 1))
def test_rebind_from_every_state(fs, udc_dir, fresh, steps, caplog):
    half_built(fs, steps)
    with caplog.at_level(logging.WARNING, logger="firmware.gadget"):
        assert gadget.rebind(CONFIG, udc_dir=udc_dir, fs=fs) == UDC
    assert fs.snapshot() == fresh(CONFIG)
    rebuilt = "rebuilding" in caplog.text
    assert rebuilt == (steps < len(OPS) - 1)  # complete, bound or not: only unbind and bind


def test_rebind_of_a_bound_gadget_unbinds_then_binds(tmp_path, udc_dir, fresh):
    fs = Recording(tmp_path / "configfs")
    gadget.setup(CONFIG, udc_dir=udc_dir, fs=fs)
    fs.calls.clear()
    gadget.rebind(CONFIG, udc_dir=udc_dir, fs=fs)
    assert fs.calls == [("write", f"{G}/UDC", b"\n"), ("write", f"{G}/UDC", f"{UDC}\n".encode())]
    assert fs.snapshot() == fresh(CONFIG)


@pytest.mark.parametrize("fail_at", range(1, len(CHANGES) + 1))
def test_failed_setup_leaves_nothing(tmp_path, udc_dir, fail_at):
    fs = Recording(tmp_path / "configfs", fail_at=fail_at)
    with pytest.raises(OSError, match="injected failure"):
        gadget.setup(CONFIG, udc_dir=udc_dir, fs=fs)
    assert fs.snapshot() == EMPTY


@pytest.mark.parametrize("first,second", [(KBD_NCM, KBD_MOUSE), (KBD_MOUSE, KBD_NCM)])
def test_changed_config_replaces_the_old_gadget(fs, udc_dir, fresh, first, second):
    gadget.setup(first, udc_dir=udc_dir, fs=fs)
    # systemctl restart after editing `functions`: ExecStop and ExecStart read the new file.
    gadget.teardown(second, fs=fs)
    assert fs.snapshot() == EMPTY
    gadget.setup(second, udc_dir=udc_dir, fs=fs)
    assert fs.snapshot() == fresh(second)
    # and back again, without a teardown in between (setup after a crashed ExecStop)
    gadget.setup(first, udc_dir=udc_dir, fs=fs)
    assert fs.snapshot() == fresh(first)
    gadget.rebind(second, udc_dir=udc_dir, fs=fs)
    assert fs.snapshot() == fresh(second)


def test_teardown_removes_what_no_config_describes(fs, udc_dir):
    gadget.setup(KBD_NCM, udc_dir=udc_dir, fs=fs)
    fs.mkdir(f"{G}/configs/c.2")  # made by hand: a second config, an os_desc link, a spare
    fs.mkdir(f"{G}/configs/c.2/strings/0x409")
    fs.symlink(f"{G}/functions/ncm.usb0", f"{G}/configs/c.2/ncm.usb0")
    fs.unlink(f"{G}/os_desc/c.1")  # os_desc takes one config (os_desc_link: EBUSY)
    fs.symlink(f"{G}/configs/c.2", f"{G}/os_desc/c.2")
    fs.mkdir(f"{G}/functions/hid.spare")
    fs.mkdir(f"{G}/strings/0x407")
    gadget.teardown(KBD_MOUSE, fs=fs)
    assert fs.snapshot() == EMPTY


def test_teardown_leaves_other_gadgets_alone(fs, udc_dir, fresh):
    other = GadgetConfig(name="other", serial="PF-0042")
    gadget.setup(other, udc_dir=udc_dir, fs=fs)
    before = fs.snapshot()
    assert gadget.teardown(CONFIG, fs=fs) == []
    assert fs.snapshot() == before


def test_cli_recovers_a_gadget_of_an_older_config(tmp_path, udc_dir):
    from firmware.cli import main

    root = tmp_path / "configfs"
    old, new = tmp_path / "old.toml", tmp_path / "new.toml"
    old.write_text('[gadget]\nserial = "PF-0042"\nfunctions = ["keyboard", "ncm"]\n')
    new.write_text('[gadget]\nserial = "PF-0042"\nfunctions = ["keyboard", "abs-mouse"]\n')
    where = ["--root", str(root)]
    assert main(["setup", "--config", str(old), *where, "--udc-dir", str(udc_dir)]) == 0
    assert main(["teardown", "--config", str(new), *where]) == 0
    assert main(["setup", "--config", str(new), *where, "--udc-dir", str(udc_dir)]) == 0
    functions = sorted(p.name for p in (root / G / "functions").iterdir())
    assert functions == ["hid.usb0", "hid.usb1"]
    assert (root / G / "UDC").read_text() == f"{UDC}\n"


def test_setup_names_the_gadget_holding_the_udc(fs, udc_dir):
    gadget.setup(GadgetConfig(name="old", serial="PF-0042"), udc_dir=udc_dir, fs=fs)
    before = fs.snapshot()
    with pytest.raises(GadgetConfigError, match="bound to another gadget, 'old'"):
        gadget.setup(CONFIG, udc_dir=udc_dir, fs=fs)
    assert fs.snapshot() == before
