"""Names that explain themselves: no module basename, and no public top-level class or
function name, defined twice in the project for different things (issue 28).

Read statically from the sources of every part. A module basename (a package counts by its
folder's name) or a public class/function name defined in more than one module fails unless
an allow-list below names it, with the modules that share it and why. An entry that no longer
matches fails too, so the lists only shrink. ``python -m tests.test_public_names`` prints the
names per package.
"""

from __future__ import annotations

import ast
import fnmatch
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PARTS = ("shaders", "bridge", "device", "trainer", "firmware")

# Modules whose basenames follow a convention, so they are not names of their own.
CONVENTIONS: dict[str, str] = {
    "trainer.commands.*": "one module per `pinfactory` subcommand, named after it "
                          "(commands/calf.py is `pinfactory calf`), and their shared helpers",
    "trainer.services.host_daemon.modules.*": "a HOST module package's files: its info.json "
                                              "says `entry = \"service:run\"`",
}

# basename -> (the modules that share it, why it is one thing or why it stays)
ALLOWED_BASENAMES: dict[str, tuple[frozenset[str], str]] = {
    "cli": (frozenset({"device.cli", "device.usb.cli", "firmware.cli",
                       "trainer.cli"}),  # the old entry point's shim; pinfactory-move: keep
            "a part's subcommand module (add_arguments/run), and the old entry point's shim"),
    "emulated": (frozenset({"device.capture.emulated", "device.hid.emulated"}),
            "device/: the emulated backend of capture and of HID, one per subsystem (outside this "
            "cut)"),
    "timing": (frozenset({"device.capture.timing", "device.hid.timing"}),
            "device/: capture's video timings and HID's report timing (outside this cut; rename "
            "with device/'s owners)"),
    "gadget": (frozenset({"device.hid.gadget", "firmware.gadget"}),
            "the USB gadget seen by the runtime (its HID nodes) and by the image (configfs)"),
    "executor": (frozenset({"device.gl.executor", "shaders.executor"}),
            "new since the plan (issue 28): one thing, or rename one (outside trainer/)"),
}

# Protocol names: every module that implements the protocol defines them, meaning one thing.
PROTOCOL_NAMES: dict[str, str] = {
    "run": "a subcommand's or a HOST service's body: run(args) / run(ctx)",
    "add_arguments": "a subcommand's parser: add_arguments(parser)",
    "main": "a module run as a program: main(argv) -> exit status",
}

# name -> (the modules that define it, why it stays)
ALLOWED_NAMES: dict[str, tuple[frozenset[str], str]] = {
    "store_rgba8": (frozenset({"shaders.reference", "trainer.library.miniconv"}),
            "one function: RGBA8 storage in numpy and in torch"),
    "rgb_to_uyvy": (frozenset({"device.capture.colour", "trainer.library.uyvy_torch"}),
            "one function: the conversion in numpy and in torch"),
    "decode_uyvy": (frozenset({"device.capture.colour", "trainer.library.uyvy_torch"}),
            "one function: the conversion in numpy and in torch"),
    "build_parser": (frozenset({"device.command_line", "trainer.services.host_daemon.daemon"}),
            "one role: the argparse parser of a program (pinfactory, the HOST daemon)"),
    "load_entry": (frozenset({
        "trainer.library.graph.build",
        "trainer.services.host_daemon.service_context",
    }),
            "one role: resolve a 'module:attr' entry (a graph unit's, a HOST service's)"),
    "load_config": (frozenset({"firmware.firstboot", "trainer.library.graph.graph_config"}),
            "one role: read and check one kind of TOML file"),
    "summary_line": (frozenset({
        "trainer.lab.distillation.state_distill",
        "trainer.library.training",
    }),
            "one role: the line a run ends with"),
    "make_env": (frozenset({"trainer.lab.calf.calf_envs", "trainer.lab.synthesis.grid_envs"}),
            "one role: an experiment's environment factory; rename to make_calf_env / "
            "make_grid_env in a follow-up"),
    "train_teacher": (frozenset({
        "trainer.lab.distillation.state_distill",
        "trainer.lab.synthesis.teacher",
    }),
            "one role for two teachers (state, synthesis); follow-up: prefix them"),
    "save_teacher": (frozenset({
        "trainer.lab.distillation.state_distill",
        "trainer.lab.synthesis.teacher",
    }),
            "one role for two teachers (state, synthesis); follow-up: prefix them"),
    "load_teacher": (frozenset({
        "trainer.lab.distillation.state_distill",
        "trainer.lab.synthesis.teacher",
    }),
            "one role for two teachers (state, synthesis); follow-up: prefix them"),
    "collect": (frozenset({
        "trainer.lab.synthesis.rollouts",
        "trainer.lab.web_students.pointing_distill",
    }),
            "one role: teacher rollouts of an experiment; follow-up: prefix them"),
    "encode": (frozenset({"bridge.packets", "trainer.services.host_daemon.local_routing"}),
            "one role: a message as its wire's bytes (bridge packets, local routing's JSON lines)"),
    "Window": (frozenset({"device.crop_check", "trainer.hosts.webhost.chromium"}),
            "one idea: a rectangle on the host's screen; follow-up: one definition"),
    "plan": (frozenset({
        "firmware.gadget",
        "trainer.hosts.webhost.scripted",
        "trainer.services.host_daemon.wiring",
    }),
            "three things (configfs steps, a DOM teacher's clicks, a HOST deploy): follow-up"),
    "check_variant_params": (frozenset({
        "trainer.lab.craft.families.catcher",
        "trainer.lab.craft.families.maze",
        "trainer.lab.craft.families.tetris",
    }),
            "one role: an ENV-CRAFT family module's check of one variant's parameters"),
    "sample_params": (frozenset({
        "trainer.lab.craft.families.catcher",
        "trainer.lab.craft.families.maze",
        "trainer.lab.craft.families.tetris",
    }),
            "one role: an ENV-CRAFT family module's parameter sampler, what its Family's "
            "sample_params returns (trainer.lab.craft.interface.Family)"),
    "validate": (frozenset({"trainer.commands.calf", "trainer.lab.synthesis.masking"}),
            "two things (CALF flags, synthesis masking validation): follow-up"),
    "Condition": (frozenset({"device.capture.conditions", "trainer.lab.synthesis.baselines"}),
            "two things (capture conditions, synthesis conditions): follow-up"),
    "load": (frozenset({"device.schema", "trainer.lab.synthesis.rollouts"}),
            "two things (a schema's file, saved rollouts): follow-up"),
    "apply": (frozenset({"firmware.firstboot", "firmware.gadget"}),
            "firmware/: two plans applied (first boot, configfs); outside this cut"),
    "open_source": (frozenset({"device.capture.source", "device.run_command"}),
            "device/: the registry's opener and the run loop's; outside this cut"),
    "ManifestError": (frozenset({
        "shaders.manifest",
        "trainer.services.host_daemon.module_packages",
    }),
            "new since the plan (issue 28): one thing, or rename one"),
    "evaluate": (frozenset({
        "trainer.lab.web_students.pointing_distill",
        "trainer.library.training",
    }),
            "new since the plan (issue 28): one thing, or rename one"),
    "imitate": (frozenset({"trainer.lab.imitation", "trainer.lab.web_students.form_units"}),
            "new since the plan (issue 28): one thing, or rename one"),
    "refusal": (frozenset({
        "device.capture.csi_model",
        "device.runtime",
        "trainer.library.run_files",
    }),
            "new since the plan (issue 28): one thing, or rename one"),
    "resolve": (frozenset({"device.entry_points", "trainer.library.task_names"}),
            "new since the plan (issue 28): one thing, or rename one"),
    "run_config": (frozenset({"trainer.commands.eval", "trainer.services.host_daemon.agent"}),
            "new since the plan (issue 28): one thing, or rename one"),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for part in PARTS for p in sorted((ROOT / part).rglob("*.py"))
            if "__pycache__" not in p.parts}


def _conventional(module: str) -> bool:
    return any(fnmatch.fnmatch(module, pattern) for pattern in CONVENTIONS)


def module_basenames() -> dict[str, set[str]]:
    """basename -> the modules (and packages) called that, conventions left out."""
    out: dict[str, set[str]] = defaultdict(set)
    for module, path in _sources().items():
        if "." not in module or path.name == "__main__.py" or _conventional(module):
            continue
        out[module.rpartition(".")[2]].add(module)
    return out


def public_names() -> dict[str, set[str]]:
    """Public top-level class and function name -> the modules that define it."""
    out: dict[str, set[str]] = defaultdict(set)
    for module, path in _sources().items():
        for node in ast.parse(path.read_text(), str(path)).body:
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef) \
                    and not node.name.startswith("_"):
                out[node.name].add(module)
    return out


def _clashes(found: dict[str, set[str]], allowed: dict[str, tuple[frozenset[str], str]],
             protocol: dict[str, str], what: str) -> list[str]:
    problems = []
    for name, modules in sorted(found.items()):
        if len(modules) < 2 or name in protocol:
            continue
        if name in allowed and allowed[name][0] == modules:
            continue
        problems.append(f"{what} {name!r} is defined by {', '.join(sorted(modules))}: rename "
                        "one, or list it (with why) in this file")
    for name, (modules, _) in sorted(allowed.items()):
        if set(found.get(name, ())) != set(modules):
            problems.append(f"{what} {name!r}: the allow-list says {sorted(modules)}, the code "
                            f"has {sorted(found.get(name, ()))}; update or remove the entry")
    return problems


def test_no_module_basename_is_defined_twice() -> None:
    problems = _clashes(module_basenames(), ALLOWED_BASENAMES, {}, "module")
    assert not problems, "\n".join(problems)


def test_no_public_class_or_function_name_is_defined_twice() -> None:
    problems = _clashes(public_names(), ALLOWED_NAMES, PROTOCOL_NAMES, "name")
    assert not problems, "\n".join(problems)


def test_a_clash_fails_and_a_stale_entry_fails() -> None:
    found = {"fit": {"a.x", "b.y"}, "run": {"a.x", "b.y"}, "once": {"a.x"}}
    assert len(_clashes(found, {}, {"run": ""}, "name")) == 1
    assert not _clashes(found, {"fit": (frozenset({"a.x", "b.y"}), "")}, {"run": ""}, "name")
    assert len(_clashes(found, {"fit": (frozenset({"a.x", "b.y"}), ""),
                                "gone": (frozenset({"a.x", "c.z"}), "")}, {"run": ""},
                        "name")) == 1


if __name__ == "__main__":
    by_package: dict[str, list[str]] = defaultdict(list)
    names = public_names()
    for module in sorted(_sources()):
        defined = sorted(n for n, ms in names.items() if module in ms)
        by_package[module.rpartition(".")[0] or module].append(
            f"  {module.rpartition('.')[2] or module}: {', '.join(defined)}")
    for package, rows in sorted(by_package.items()):
        print(package)
        print("\n".join(rows))
