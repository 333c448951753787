"""Graph configs: TOML loading and the validation errors, each naming the unit or edge."""

from __future__ import annotations

import textwrap

import pytest

from trainer.graph import load_config, parse_config

GOOD = """
[graph]
root = "manager"
max_depth = 2

[units.manager]
kind = "rule"
entry = "trainer.graph.rules:cartpole_manager"
params = {}
edges = ["stabiliser", "recenter"]

[units.stabiliser]
kind = "rule"
entry = "tests.trainer.graph_helpers:first_successor"
k_min = 2
k_max = 10

[units.recenter]
kind = "rule"
entry = "tests.trainer.graph_helpers:first_successor"
placement = "desktop"
deadline_ms = 50
fallback = "stabiliser"

[env]
id = "CartPole-v1"
control_period_ms = 20
"""


def units(**bodies) -> dict:
    return {"graph": {"root": "m", **bodies.pop("graph", {})}, "units": bodies}


def test_good_config_loads_from_file(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text(textwrap.dedent(GOOD))
    cfg = load_config(path)
    spec = cfg.spec
    assert list(spec.units) == ["manager", "stabiliser", "recenter"]
    assert spec.successors("manager") == ("stabiliser", "recenter")
    assert (spec.units["stabiliser"].k_min, spec.units["stabiliser"].k_max) == (2, 10)
    assert spec.units["recenter"].placement == "desktop"
    assert spec.units["recenter"].fallback == "stabiliser"
    assert spec.units["manager"].options["entry"].endswith("cartpole_manager")
    assert cfg.env["control_period_ms"] == 20 and cfg.base_dir == tmp_path


@pytest.mark.parametrize("raw, message", [
    (units(m={"edges": ["ghost"]}), r"edge 'm' -> 'ghost': unknown unit 'ghost'"),
    (units(m={}, lonely={}), r"unit 'lonely' is unreachable from root 'm'"),
    (units(m={"edges": ["a"]}, a={"k_min": 5, "k_max": 3}),
     r"unit 'a': k_min=5 exceeds k_max=3"),
    (units(m={"edges": ["a"]}, a={"edges": ["m"], "k_max": 4}),
     r"cycle m -> a -> m has no bound: max_depth is unset"),
    (units(m={"edges": ["a"]}, a={"edges": ["m"], "k_max": 4}, graph={"max_depth": 3}),
     r"cycle m -> a -> m has no bound: unit 'm' has k_max unset"),
    (units(m={"edges": ["a"]}, a={"placement": "cloud"}),
     r"unit 'a': placement='cloud' is not one of device, desktop"),
    (units(m={"edges": ["a"]}, a={"fallback": "nobody"}), r"fallback='nobody' is not a unit"),
    (units(m={"edges": ["a"]}, a={"deadline_ms": 20}), r"deadline_ms=20 needs a fallback"),
    (units(m={"kind": "magic"}), r"unit 'm': kind='magic' is not one of"),
    (units(m={"k_max": "ten"}), r"unit 'm': k_max='ten' is not an integer"),
    ({"graph": {"root": "x"}, "units": {"m": {}}}, r"root='x' is not a unit"),
    ({"units": {"m": {}}}, r"\[graph\] root is missing"),
])
def test_bad_configs_are_refused_naming_the_problem(raw, message):
    with pytest.raises(ValueError, match=message):
        parse_config(raw)


def test_bounded_cycle_is_accepted():
    cfg = parse_config(units(m={"edges": ["a"], "k_max": 5}, a={"edges": ["m"], "k_max": 4},
                             graph={"max_depth": 3}))
    assert cfg.spec.max_depth == 3


def test_invalid_toml_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[graph\nroot=")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        load_config(path)
