"""The typed config engine (device.schema) and the device.toml schema built on it."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from device.config import DEVICE_SCHEMA, DeviceConfig, load_device_config, load_gadget_config
from device.schema import (
    REQUIRED,
    Bool,
    ConfigError,
    Either,
    Float,
    Int,
    Key,
    List,
    Schema,
    Str,
    Table,
    TableArray,
    Tables,
    flags_from_schema,
    load_with_args,
    markdown,
    setting,
    table_of,
)
from device.usb.identity import GadgetConfigError


def write(tmp_path, text, name="device.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, message", [
    ("[contrl]\ndecisions = 3",
     r"device\.toml: \[contrl\]: unknown table; known: server, encoder, capture, control, "
     r"actuator, gadget, can$"),
    ('[server]\nport = "7600"', r"device\.toml: \[server\] port = '7600': expected an integer "
                                r"1\.\.65535$"),
    ("[server]\nport = true", r"\[server\] port = True: expected an integer 1\.\.65535$"),
    ("[server]\nport = 99999", r"\[server\] port = 99999: expected an integer 1\.\.65535$"),
    ('[control]\ndeadline_ms = "100ms"',
     r"\[control\] deadline_ms = '100ms': expected a number in \(0, 60000\]$"),
    ("[control]\ndeadline_ms = 0", r"deadline_ms = 0: expected a number in \(0, 60000\]"),
    ("[control]\ndecisions = 5.5", r"\[control\] decisions = 5\.5: expected an integer >= 0$"),
    ("[control]\ndecisions = -1", r"\[control\] decisions = -1: expected an integer >= 0$"),
    ("[server]\ntls = 1", r"\[server\] tls = 1: expected true or false$"),
    ("[capture]\ncrop = [0, 0, 10]",
     r"\[capture\] crop = \[0, 0, 10\]: expected a list of 4 integers, each an integer >= 0$"),
    ('[capture]\npaths = ["a.png", 3]', r"\[capture\] paths\[1\] = 3: expected a non-empty "
                                        r"string$"),
    ('[actuator]\ntype = "serial"',
     r"\[actuator\] type = 'serial': expected one of 'hid', 'can', 'log'$"),
    ('[capture]\nsource = "emulated"',
     r"device\.toml: \[capture\] source: unknown key; known: type, device, control, "
     r"display, paths, mode, fps, crop, crop_check$"),
    ('[actuator]\nkind = "log"',
     r"device\.toml: \[actuator\] kind: unknown key; known: type, mapping, button, node, tap_ms$"),
    ("[server]\nprot = 1", r"\[server\] prot: unknown key; known: host, port, device_id, "
                           r"key_file, tls, server_hostname, transport, hub, hub_seed_file, "
                           r"hub_ca_file, policy$"),
    ("server = 5", r"\[server\] = 5: expected a table$"),
    ('[gadget]\ncolour = "red"', r"\[gadget\] colour: unknown key; known: name, vendor_id"),
    ("[can]\nchanel = 'can1'", r"\[can\] chanel: unknown key; known: frames, interface"),
    ("[server", r"device\.toml: not valid TOML"),
])
def test_a_bad_device_toml_is_one_line_naming_file_table_key_value_and_limit(
        tmp_path, text, message):
    with pytest.raises(ConfigError, match=message) as info:
        load_device_config(write(tmp_path, text))
    assert "\n" not in str(info.value) and isinstance(info.value, ValueError)


def test_ints_are_taken_for_numbers_and_defaults_come_from_the_schema(tmp_path):
    cfg = load_device_config(write(tmp_path, "[control]\ndeadline_ms = 50\n[capture]\nfps = 10"))
    assert cfg.control.deadline_ms == 50.0 and isinstance(cfg.control.deadline_ms, float)
    assert cfg.capture.fps == 10.0 and isinstance(cfg.capture.fps, float)
    assert load_device_config(write(tmp_path, "")) == DeviceConfig()
    server = DEVICE_SCHEMA.table.key("server").kind
    assert server.defaults() == dataclasses.asdict(DeviceConfig().server)
    assert server.key("port").default == 7600 == DeviceConfig().server.port


def test_every_part_checks_the_whole_file(tmp_path):
    # the run loop refuses a typo in the firmware's table, and the firmware one in the run loop's
    with pytest.raises(ConfigError, match=r"\[gadget\] vendorid: unknown key"):
        load_device_config(write(tmp_path, "[gadget]\nvendorid = 1"))
    with pytest.raises(GadgetConfigError, match=r"\[control\] decisions = 5\.5"):
        load_gadget_config(write(tmp_path, "[gadget]\n[control]\ndecisions = 5.5"))
    both = load_device_config(write(tmp_path, '[gadget]\nserial = "42"\n[server]\nport = 1'))
    assert both.gadget.serial == "42" and both.server.port == 1 and both.can is None


def test_a_config_built_in_code_is_checked_as_a_file_is():
    cfg = DeviceConfig()
    cfg.validate()
    cfg.server.port = 0
    with pytest.raises(ConfigError, match=r"\[server\] port = 0: expected an integer 1\.\.65535"):
        cfg.validate()


# --- the engine on its own -------------------------------------------------------------------

@dataclasses.dataclass
class Job:
    """A job."""

    name: str = setting(kind=Str(min_len=1), doc="what to call it")
    retries: int = setting(3, Int(0, 10), "tries after the first")
    rate: float = setting(1.0, Float(0, lo_open=True), "per second")
    tags: list[str] = setting(["a"], List(Str()), "labels")
    verbose: bool = setting(False, Bool())


JOB = table_of(Job)


def test_table_of_a_dataclass_builds_it_and_copies_list_defaults():
    job = JOB.check({"name": "x", "rate": 2})
    assert job == Job(name="x", retries=3, rate=2.0, tags=["a"])
    job.tags.append("b")
    assert Job(name="y").tags == ["a"] and JOB.key("tags").default == ["a"]
    with pytest.raises(ConfigError, match=r"^name: missing; expected a non-empty string$"):
        JOB.check({})
    with pytest.raises(ConfigError, match=r"^retries = 11: expected an integer 0\.\.10$"):
        JOB.check({"name": "x", "retries": 11})
    with pytest.raises(ConfigError, match=r"^rate = inf: expected a number > 0$"):
        JOB.check({"name": "x", "rate": float("inf")})


def test_nested_tables_name_their_place():
    inner = Table((Key("id", Int(0)), Key("what", Either((Str(("last",)), Int(0))), "last")))
    outer = Table((Key("bus", Table((Key("items", TableArray(inner)),)), None),
                   Key("units", Tables(inner), {})))
    got = outer.check({"bus": {"items": [{"id": 1}, {"id": 2, "what": 4}]},
                       "units": {"a": {"id": 0}}})
    assert got["bus"]["items"] == ({"id": 1, "what": "last"}, {"id": 2, "what": 4})
    assert got["units"] == {"a": {"id": 0, "what": "last"}}
    with pytest.raises(ConfigError, match=r"^\[bus\.items\[1\]\] id = -1: expected an integer"):
        outer.check({"bus": {"items": [{"id": 1}, {"id": -1}]}})
    with pytest.raises(ConfigError, match=r"^\[units\.a\] what = 'first': expected one of "
                                          r"'last' or an integer >= 0$"):
        outer.check({"units": {"a": {"id": 1, "what": "first"}}})
    with pytest.raises(ConfigError, match=r"^\[buss\]: unknown table; known: bus, units$"):
        outer.check({"buss": {}})
    assert outer.check({}) == {"bus": None, "units": {}}


def test_secret_values_are_not_repeated_in_errors():
    table = Table((Key("psk", Str(min_len=8, secret=True)),))
    with pytest.raises(ConfigError) as info:
        table.check({"psk": "hunter2"})
    assert "hunter2" not in str(info.value) and "psk = (not shown)" in str(info.value)


def test_load_with_args_overlays_the_flags_given_on_the_file(tmp_path):
    path = write(tmp_path, 'name = "from-file"\nretries = 5\n', "job.toml")
    parser = argparse.ArgumentParser()
    parser.add_argument("--config")
    parser.add_argument("--name", required=True)
    parser.add_argument("--retries", type=int, default=9)
    parser.add_argument("--verbose", action="store_true")
    flags_from_schema(parser, JOB)
    assert parser.get_default("retries") == 3  # the schema's default, not the flag's own
    assert "(required, here or in --config)" in parser.format_help()
    args = parser.parse_args(["--config", str(path), "--retries", "7"])
    job = load_with_args(JOB, args.config, args)
    assert (job.name, job.retries, job.verbose) == ("from-file", 7, False)
    # a flag left at its default does not override the file; one given does, even if equal
    assert load_with_args(JOB, str(path), parser.parse_args(["--config", str(path)])).retries == 5
    args = parser.parse_args(["--config", str(path), "--retries", "3", "--verbose"])
    assert (load_with_args(JOB, args.config, args).retries, args.verbose) == (3, True)
    # the file is checked on its own first, so its mistakes name it
    write(tmp_path, 'name = "x"\nretries = "5"\n', "job.toml")
    with pytest.raises(ConfigError, match=r"job\.toml: retries = '5': expected an integer"):
        load_with_args(JOB, str(path), parser.parse_args(["--config", str(path)]))
    with pytest.raises(ConfigError, match=r"^--name is required \(or name = \.\.\. in --config"):
        load_with_args(JOB, None, parser.parse_args([]))
    with pytest.raises(FileNotFoundError, match="none.toml: config file not found"):
        load_with_args(JOB, str(tmp_path / "none.toml"), args)


def test_markdown_lists_every_key_with_type_default_and_allowed_values():
    text = markdown(Schema("job", Table((Key("job", JOB, REQUIRED),)), "A job file."))
    assert text.startswith("## job\n\nA job file.\n")
    assert "### `[job]`" in text
    assert "| `retries` | integer | `3` | 0..10 | tries after the first |" in text
    assert "| `name` | string | required | non-empty | what to call it |" in text
    assert '| `tags` | list of strings | `["a"]` |  | labels |' in text
