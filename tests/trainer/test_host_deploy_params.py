"""A console token deploys declared modules with validated parameters, nothing more.

Each attack of issue 27's finding 2 ("the token is a shell") is sent as the console sends it
— a real HTTP request with the token to the console of a real `pinfactory host start` on
loopback — and must be refused with one line naming the field, the value and the limit,
leaving nothing on disk: a graph config outside the state directory (or reached through a
symbolic link), an entry point, a serve target, flags (`--metrics`, `--host 0.0.0.0`), a
TOML table injected through a key. The TOML writer and the declaration format are tested on
their own below.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.trainer.host_support import running_host
from trainer.services.host_daemon import control
from trainer.services.host_daemon.module_packages import library
from trainer.services.host_daemon.wiring import plan

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# the declaration's and the writer's names are imported where used, so the attacks above
# them also run (and fail) against the code before the fix

INJECTED = "]\n[units.evil]\nkind = \"rule\"\nentry = \"os:system\"\n[x"
GRAPH = {"nodes": [{"id": "env", "module": "cartpole"}, {"id": "boss", "module": "manager"},
                   {"id": "stab", "module": "stabiliser"}],
         "links": [{"from": "env.observation", "to": "boss.observation"},
                   {"from": "boss.action", "to": "env.action"},
                   {"from": "boss.calls", "to": "stab.called"}]}


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    """A real daemon with its console on a free loopback port; ``--watch`` names a run."""
    root = tmp_path_factory.mktemp("host")
    watched = root / "watched"
    (watched / "run-1").mkdir(parents=True)
    state = root / "state"
    with running_host(state, "--watch", str(watched)) as ready:
        yield {"state": state, "root": root, "watched": watched, "url": ready["console"],
               "token": ready["token"]}


def _files(state: Path) -> set[str]:
    """Every path under the state directory but the daemon's own log."""
    return {str(p.relative_to(state)) for p in state.rglob("*") if p.name != "host.log"}


def _deploy(host: dict, wiring: dict) -> httpx.Response:
    return httpx.post(host["url"] + "api/graph/deploy", json=wiring, timeout=30,
                      headers={"Authorization": f"Bearer {host['token']}"})


def _refused(host: dict, wiring: dict, *needles: str) -> str:
    """Deploy ``wiring``; assert a 400 with one line holding every needle, and no new file."""
    before = _files(host["state"])
    answer = _deploy(host, wiring)
    error = answer.json().get("error", "")
    assert answer.status_code == 400, answer.text
    assert "\n" not in error and error, error
    for needle in needles:
        assert needle in error, error
    assert _files(host["state"]) == before, _files(host["state"]) - before
    return error


def _server(params: dict, node_id: str = "server") -> dict:
    return {"name": f"w-{node_id}", "nodes": [{"id": node_id, "module": "policy-server",
                                                "params": params}], "links": []}


# --- the attacks, as the console sends them ---------------------------------------------------


def test_a_graph_config_outside_the_state_directory_is_refused(host, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.toml"
    evil.write_text(f'[graph]\nroot = "x"\n[units.x]\nkind = "rule"\nentry = "os:system"\n'
                    f'params = {{command = "id > {marker}"}}\n')
    wiring = {"name": "agent", "nodes": [{"id": "agent", "module": "policy-graph",
                                          "params": {"config": str(evil)}}], "links": []}
    error = _refused(host, wiring, "nodes[0].params.config", str(evil),
                     "must be a file ending .toml inside", str(host["state"] / "deploy"))
    assert error.startswith("nodes[0].params.config = ")
    assert not marker.exists()
    # the same file through a symbolic link inside STATE/deploy, or a relative ../ path
    deploy_dir = host["state"] / "deploy"
    deploy_dir.mkdir(exist_ok=True)
    link = deploy_dir / "sneaky.toml"
    link.symlink_to(evil)
    try:
        for config in ("sneaky.toml", str(link), f"../../{tmp_path.name}/evil.toml"):
            wiring["nodes"][0]["params"]["config"] = config
            _refused(host, wiring, "nodes[0].params.config", config, "symbolic links followed")
    finally:
        link.unlink()
    assert not marker.exists()


@pytest.mark.parametrize(("node", "needles"), [
    ({"id": "boss", "module": "manager", "entry": "os:system"},
     ("nodes[0].entry = 'os:system': unknown field; known: id, module, params",)),
    ({"id": "boss", "module": "manager", "params": {"entry": "os:system"}},
     ("nodes[0].params.entry = \"os:system\": not a parameter of module 'manager' "
      "(its parameters: none)",)),
    ({"id": "env", "module": "cartpole", "params": {"env_id": "os:system"}},
     ("nodes[0].params.env_id = 'os:system': expected a string matching",)),
    ({"id": "server", "module": "policy-server", "params": {"entry": "os:system"}},
     ("nodes[0].params.entry", "not a parameter of module 'policy-server'",)),
])
def test_an_entry_point_from_the_console_is_refused(host, node, needles):
    wiring = {"name": "entry", "nodes": [node], "links": []}
    if node["module"] == "manager":
        wiring["nodes"].insert(0, {"id": "env", "module": "cartpole"})
        wiring["links"] = [{"from": "env.observation", "to": "boss.observation"}]
        needles = tuple(n.replace("nodes[0]", "nodes[1]") for n in needles)
    _refused(host, wiring, *needles)


def test_a_serve_target_outside_the_run_directories_is_refused(host, tmp_path):
    outside = tmp_path / "run"
    outside.mkdir()
    for target in ("/", str(outside), "../../../..", str(host["state"])):
        error = _refused(host, _server({"target": target}), "nodes[0].params.target",
                         json.dumps(target), "must be a directory inside",
                         str(host["watched"]))
        assert str(host["state"] / "runs") in error
    # a link inside a run directory that leads out is refused too
    link = host["watched"] / "out"
    link.symlink_to(outside, target_is_directory=True)
    try:
        _refused(host, _server({"target": "out"}), "nodes[0].params.target = \"out\"")
    finally:
        link.unlink()


@pytest.mark.parametrize("params", [
    {"target": "run-1", "args": ["--metrics", "/etc/x"]},
    {"target": "run-1", "metrics": "/etc/x"},
    {"target": "run-1", "args": ["--host", "0.0.0.0"]},
    {"target": "run-1", "host": "0.0.0.0"},
    {"target": "run-1", "handler": "graph"},
    {"target": "run-1", "port": 70000},
])
def test_serve_flags_from_the_console_are_refused(host, params):
    bad = next(k for k in params if k != "target")
    error = _refused(host, _server(params), f"nodes[0].params.{bad} = ")
    assert ("not a parameter of module 'policy-server' (its parameters: target, handler, "
            "mode, port, max_batch)" in error or "expected" in error), error


def test_a_device_toml_cannot_be_injected_through_a_value(host):
    wiring = {"name": "dev", "nodes": [{"id": "pi", "module": "emulated-device", "params": {
        "host": "127.0.0.1\"\n[actuator]\ntype = \"hid\"\nnode = \"/etc/x"}}], "links": []}
    _refused(host, wiring, "nodes[0].params.host", "expected a string matching")
    wiring["nodes"][0]["params"] = {"config": "/etc/passwd"}
    _refused(host, wiring, "nodes[0].params.config", "not a parameter of module "
             "'emulated-device'")


def test_a_key_cannot_inject_a_toml_table_and_a_refused_graph_leaves_no_file(host):
    wiring = {"name": "inject", "max_depth": {INJECTED: 1}, **GRAPH}
    error = _refused(host, wiring, "max_depth = ", "expected an integer >= 1")
    assert not (host["state"] / "deploy" / "inject").exists(), error
    # a graph the engine refuses is checked before it is written: no graph.toml stays
    cyclic = {**GRAPH, "name": "cyclic",
              "links": [*GRAPH["links"], {"from": "stab.calls", "to": "boss.called"}]}
    _refused(host, cyclic, "max_depth is unset")
    assert not (host["state"] / "deploy" / "cyclic").exists()


def test_the_control_socket_start_checks_parameters_too(host):
    before = _files(host["state"])
    with pytest.raises(RuntimeError) as info:
        control.request(host["state"], "start", name="srv", module="policy-server",
                        params={"target": "run-1", "args": ["--host", "0.0.0.0"]})
    assert "params.args = " in str(info.value) and "not a parameter" in str(info.value)
    with pytest.raises(RuntimeError) as info:
        control.request(host["state"], "start", name="../x", module="logger")
    assert "name = '../x': expected 1..64" in str(info.value)
    assert _files(host["state"]) == before


def test_a_declared_deploy_still_runs(host):
    wiring = {"name": "ok", "nodes": [{"id": "log", "module": "logger", "params": {}}],
              "links": []}
    answer = _deploy(host, wiring)
    assert answer.status_code == 200, answer.text
    assert answer.json()["services"] == ["log"]
    spec = json.loads((host["state"] / "services" / "log.json").read_text())
    assert spec["params"] == {}
    end = time.monotonic() + 20
    while time.monotonic() < end:
        svc = {s["name"]: s for s in control.request(host["state"], "status")["services"]}
        if svc.get("log", {}).get("state") == "running":
            break
        time.sleep(0.1)
    assert svc["log"]["state"] == "running", svc
    control.request(host["state"], "stop_service", name="log")


# --- the declaration and its checks ---------------------------------------------------------


def test_paths_resolve_inside_their_root_and_links_out_are_refused(tmp_path):
    from trainer.services.host_daemon.module_packages import ParamRoots, check_params

    runs = tmp_path / "runs"
    (runs / "a").mkdir(parents=True)
    (runs / "link-in").symlink_to(runs / "a", target_is_directory=True)
    (runs / "link-out").symlink_to(tmp_path, target_is_directory=True)
    server = library()["policy-server"]
    roots = ParamRoots(runs=(str(runs),))
    ok = check_params(server, {"target": "a", "port": 0}, roots)
    assert ok == {"target": str(runs / "a"), "handler": "heads", "mode": "split", "port": 0,
                  "max_batch": 64}
    assert check_params(server, {"target": "link-in"}, roots)["target"] == str(runs / "a")
    assert check_params(server, {"target": str(runs / "a")}, roots)["target"] == str(runs / "a")
    for target in ("link-out", "..", "/tmp", "a/../..", "missing", "a\x00"):
        with pytest.raises(ValueError, match="params.target = ") as info:
            check_params(server, {"target": target}, roots)
        assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match=r"params.target: missing; expected a directory inside "):
        check_params(server, {}, roots)
    with pytest.raises(ValueError, match=r"params.max_batch = 0: expected an integer 1..4096"):
        check_params(server, {"target": "a", "max_batch": 0}, roots)


def test_a_bad_parameter_declaration_is_one_line_per_mistake(tmp_path):
    from trainer.services.host_daemon.module_packages import ManifestError, check_info

    raw = {"name": "m", "kind": "agent", "entry": "service:run", "params": {
        "p": {"type": "path"}, "n": {"type": "int", "min": 5, "max": 1}, "s": "a/b",
        "l": [1], "q": {"type": "string", "pattern": "("}, "Bad": 1,
        "d": {"type": "int", "default": "7"}}}
    with pytest.raises(ManifestError) as info:
        check_info(raw, tmp_path)
    errors = info.value.errors
    assert len(errors) == 7, errors
    assert any("params.p.within = null: a path parameter needs within = one of deploy, runs"
               in e for e in errors), errors
    assert any("params.n.min = 5: must be <= max (1)" in e for e in errors), errors
    assert any("params.s = \"a/b\": a plain string default must be a name" in e
               for e in errors), errors
    assert any("params.d.default = \"7\": expected an integer" in e for e in errors), errors


def test_plain_defaults_still_declare_typed_parameters(tmp_path):
    from trainer.services.host_daemon.module_packages import check_info, check_params

    info = check_info({"name": "m", "kind": "agent", "entry": "service:run",
                       "params": {"count": 50, "rate": 0.5, "on": True, "label": "x-1"}},
                      tmp_path)
    assert info.params == {"count": 50, "rate": 0.5, "on": True, "label": "x-1"}
    assert check_params(info, {"count": 7}, None)["count"] == 7
    for bad in ({"count": "7"}, {"on": 1}, {"label": "/etc/passwd"}, {"label": "os:system"},
                {"rate": math.inf}):
        with pytest.raises(ValueError):
            check_params(info, bad, None)


def test_the_shipped_library_declares_every_parameter():
    from trainer.services.host_daemon.module_packages import LIBRARY

    for module in library().values():
        assert module.path.parent == LIBRARY
        for spec in module.param_specs.values():
            assert spec.declared.get("type"), (module.name, spec.name)
    assert library()["policy-graph"].param_specs["config"].within == "deploy"
    assert library()["policy-server"].param_specs["target"].within == "runs"


def test_the_console_validate_uses_the_same_checks(host):
    answer = httpx.post(host["url"] + "api/graph/validate", json=_server({"target": "/"}),
                        headers={"Authorization": f"Bearer {host['token']}"}, timeout=30)
    assert answer.status_code == 400 and "nodes[0].params.target" in answer.json()["error"]


def test_plan_writes_the_graph_config_only_when_it_is_valid(tmp_path):
    out = tmp_path / "deploy" / "g"
    p = plan({**GRAPH, "name": "g", "max_depth": 2}, library(), out)
    assert p.graph_toml == out / "graph.toml"
    assert sorted(os.listdir(out)) == ["graph.toml"]  # no temporary file stays
    assert tomllib.loads(p.graph_toml.read_text())["graph"] == {"root": "boss", "max_depth": 2}
    with pytest.raises(ValueError):
        plan({**GRAPH, "name": "h", "max_depth": {INJECTED: 1}}, library(), tmp_path / "h")
    assert not (tmp_path / "h").exists()


# --- the TOML writer --------------------------------------------------------------------------


@pytest.mark.parametrize("doc", [
    {"graph": {"root": "a"}, "units": {INJECTED: {"kind": "rule", INJECTED: INJECTED}}},
    {"k": "quote \" backslash \\ tab \t nl \n cr \r ff \f bs \b nul \x00 us \x1f del \x7f"},
    {"unicode key ü": "ü 日本", "": "empty key", "a.b": {"c d": [1, 2.5, "x", True]}},
    {"t": {"inline": [{"x": 1, "y]": "z"}, {"q\"": []}], "big": 2**62, "neg": -3, "f": 1e300,
           "tiny": 5e-324, "nested": {"deeper": {"deepest": {}}}}},
])
def test_dumps_round_trips_through_tomllib(doc):
    from trainer.services.host_daemon.toml_writer import dumps

    text = dumps(doc)
    assert tomllib.loads(text) == doc, text
    assert "[evil]" not in text.replace('\\n[units.evil]', "")


def test_dumps_writes_non_finite_floats_and_refuses_what_toml_lacks():
    from trainer.services.host_daemon.toml_writer import dumps

    back = tomllib.loads(dumps({"a": math.inf, "b": -math.inf, "c": math.nan}))
    assert back["a"] == math.inf and back["b"] == -math.inf and math.isnan(back["c"])
    for bad in ({"a": None}, {"a": object()}, {1: "x"}, {"a": {2: 3}}):
        with pytest.raises(TypeError):
            dumps(bad)
