"""Graph configs: TOML loading and the validation errors, each naming the unit or edge."""

from __future__ import annotations

import textwrap

import pytest

from trainer.library.graph import load_config, parse_config

GOOD = """
[graph]
root = "manager"
max_depth = 2

[units.manager]
kind = "rule"
entry = "trainer.library.graph.rules:cartpole_manager"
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
     r"\[units\.a\] placement = 'cloud': expected one of 'device', 'desktop'"),
    (units(m={"edges": ["a"]}, a={"fallback": "nobody"}), r"fallback='nobody' is not a unit"),
    (units(m={"edges": ["a"]}, a={"deadline_ms": 20}), r"deadline_ms=20\.0 needs a fallback"),
    (units(m={"kind": "magic"}),
     r"\[units\.m\] kind = 'magic': expected one of 'rule', 'sb3', 'torch'"),
    (units(m={"k_max": "ten"}), r"\[units\.m\] k_max = 'ten': expected an integer >= 1"),
    ({"graph": {"root": "x"}, "units": {"m": {}}}, r"root='x' is not a unit"),
    ({"units": {"m": {}}}, r"\[graph\]: missing; expected a table"),
    ({"graph": {}, "units": {"m": {}}}, r"\[graph\] root: missing; expected a non-empty string"),
    ({"graph": {"root": "m"}, "units": {}}, r"\[units\] is empty"),
    (units(m={"kmax": 25}), r"\[units\.m\] kmax: unknown key; known: kind, edges, k_min, k_max,"),
    (units(m={}, graph={"maxdepth": 2}),
     r"\[graph\] maxdepth: unknown key; known: root, max_depth"),
    ({**units(m={}), "enviro": {}},
     r"\[enviro\]: unknown table; known: graph, units, env, network"),
    ({**units(m={}), "network": {"preset": "wifi"}},
     r"\[network\] preset = 'wifi': expected one of 'ethernet-clean', 'wifi-normal'"),
    (units(m={"edges": "a"}), r"\[units\.m\] edges = 'a': expected a list of strings"),
    (units(m={"k_max": True}), r"\[units\.m\] k_max = True: expected an integer >= 1"),
    (units(m={"entry": "nocolon"}), r"entry = 'nocolon': expected an entry 'package\.module:"),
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


def test_kmax_typo_is_an_error_naming_the_file_and_the_known_keys(tmp_path):
    path = tmp_path / "graph.toml"
    path.write_text('[graph]\nroot = "m"\n[units.m]\nentry = "a.b:c"\nkmax = 25\n')
    with pytest.raises(ValueError, match=r"graph\.toml: \[units\.m\] kmax: unknown key; known: "
                                         r"kind, edges, k_min, k_max"):
        load_config(path)
    path.write_text('[graph]\nroot = "m"\n[units.m]\nentry = "a.b:c"\nk_max = 25\n')
    assert load_config(path).spec.units["m"].k_max == 25


def test_options_hold_only_the_keys_given_and_env_keeps_its_keys():
    cfg = parse_config({**units(m={"entry": "a.b:c", "params": {"x": 1}}),
                        "env": {"id": "CartPole-v1"}, "network": {"seed": 3}})
    assert cfg.spec.units["m"].options == {"entry": "a.b:c", "params": {"x": 1}}
    assert cfg.env == {"id": "CartPole-v1"} and cfg.network == {"seed": 3}
    assert parse_config(units(m={})).env == {}


def test_example_graph_config_is_valid(tmp_path):
    from trainer.library.graph.example import write_example

    cfg = load_config(write_example(tmp_path))
    assert cfg.spec.root == "manager" and cfg.network["preset"] == "wifi-normal"
