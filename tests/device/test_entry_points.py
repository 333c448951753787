"""The one "module:attribute" resolver: a good spec, and one line for each kind of bad one."""

from __future__ import annotations

import pytest

from device.entry_points import EntryPointError, resolve
from device.schema import Deferred


def test_a_good_spec_resolves_to_its_attribute_and_its_attribute_s_attribute() -> None:
    assert resolve("device.schema:Deferred") is Deferred
    assert resolve("device.schema:Deferred.resolve") is Deferred.resolve


@pytest.mark.parametrize(("spec", "message"), [
    ("device.schema", "'device.schema' is not 'module:attribute'"),
    ("device.no_such_module:x", "'device.no_such_module:x': no module named "
                                "'device.no_such_module'"),
    ("device.schema:NoSuchName", "'device.schema:NoSuchName': module 'device.schema' has no "
                                 "attribute 'NoSuchName'"),
])
def test_a_bad_spec_is_refused_in_one_line(spec: str, message: str) -> None:
    with pytest.raises(EntryPointError) as info:
        resolve(spec)
    assert str(info.value) == message


def test_a_missing_library_inside_an_existing_module_still_names_the_library(tmp_path,
                                                                          monkeypatch) -> None:
    (tmp_path / "needs_lib.py").write_text("import no_such_library_here\nX = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError, match="no_such_library_here"):
        resolve("needs_lib:X")
