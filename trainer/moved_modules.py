"""Old module names of trainer/ (before its layers, issue 28) as aliases of the new ones.

Run directories, graph configs and module packages written before the move name classes and
entries by their old dotted names (``trainer.extractor:MiniConvExtractor``). Importing an old
name gives the new module itself (the same module object, not a copy), with a
DeprecationWarning naming the new spelling. Code in this repository uses the new names only;
the import tests read those. Installed by ``trainer/__init__.py``.
pinfactory-move: keep (the script that moved the modules never rewrites this file)
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings

# old dotted name -> new; the longest old name that is the module or a package above it wins
MOVED: dict[str, str] = {
    "trainer.miniconv": "trainer.library.miniconv",
    "trainer.extractor": "trainer.library.extractor",
    "trainer.envs": "trainer.library.pixel_envs",
    "trainer.training": "trainer.library.training",
    "trainer.run_files": "trainer.library.run_files",
    "trainer.procs": "trainer.library.procs",
    "trainer.uyvy": "trainer.library.uyvy_torch",
    "trainer.parity": "trainer.library.parity",
    "trainer.encoder_tuning": "trainer.library.encoder_tuning",
    "trainer.task_names": "trainer.library.task_names",
    "trainer.net": "trainer.library.net",
    "trainer.serve": "trainer.library.serve",
    "trainer.serve.server": "trainer.library.serve.policy_server",
    "trainer.graph": "trainer.library.graph",
    "trainer.graph.config": "trainer.library.graph.graph_config",
    "trainer.graph.spec": "trainer.library.graph.graph_spec",
    "trainer.graph.errors": "trainer.library.graph.graph_errors",
    "trainer.graph.trace": "trainer.library.graph.call_trace",
    "trainer.routing": "trainer.library.routing",
    "trainer.routing.metrics": "trainer.library.routing.routing_metrics",
    "trainer.emulation": "trainer.hosts.emulation",
    "trainer.emulation.host": "trainer.hosts.emulation.gym_host",
    "trainer.webhost": "trainer.hosts.webhost",
    "trainer.webhost.host": "trainer.hosts.webhost.web_host",
    "trainer.webhost.typing": "trainer.hosts.webhost.keyboard_text",
    "trainer.webhost.deploy": "trainer.hosts.webhost.device_config",
    "trainer.calf": "trainer.lab.calf",
    "trainer.calf.envs": "trainer.lab.calf.calf_envs",
    "trainer.calf.training": "trainer.lab.calf.calf_training",
    "trainer.graph.synth": "trainer.lab.synthesis",
    "trainer.graph.synth.distill": "trainer.lab.synthesis.unit_pretraining",
    "trainer.graph.synth.envs": "trainer.lab.synthesis.grid_envs",
    "trainer.graph.synth.nets": "trainer.lab.synthesis.graph_nets",
    "trainer.distill": "trainer.lab.distillation.state_distill",
    "trainer.privileged": "trainer.lab.distillation.privileged_critic",
    "trainer.linear_teacher": "trainer.lab.distillation.linear_teacher",
    "trainer.grid_teacher": "trainer.lab.distillation.grid_teacher",
    "trainer.task_states": "trainer.lab.distillation.task_states",
    "trainer.webhost.distill": "trainer.lab.web_students.pointing_distill",
    "trainer.webhost.student": "trainer.lab.web_students.pointing_student",
    "trainer.webhost.form_units": "trainer.lab.web_students.form_units",
    "trainer.imitation": "trainer.lab.imitation",
    "trainer.host": "trainer.services.host_daemon",
    "trainer.host.service": "trainer.services.host_daemon.service_context",
    "trainer.host.routing": "trainer.services.host_daemon.local_routing",
    "trainer.host.units": "trainer.services.host_daemon.rule_units",
    "trainer.host.manifest": "trainer.services.host_daemon.module_packages",
    "trainer.console": "trainer.services.console",
    "trainer.console.metrics": "trainer.services.console.metrics_reader",
    "trainer.nexus": "trainer.services.nexus",
    "trainer.nexus.netns": "trainer.services.nexus.nat_netns",
    "trainer.config": "trainer.commands.train_config",
}
_LONGEST_FIRST = sorted(MOVED, key=len, reverse=True)


def current_name(name: str) -> str | None:
    """The new name of the old module ``name``, or None when ``name`` did not move."""
    for old in _LONGEST_FIRST:
        if name == old or name.startswith(old + "."):
            return MOVED[old] + name[len(old):]
    return None


class _Aliases(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old name and loads it as the module under its new name."""

    def find_spec(self, fullname, path=None, target=None):  # type: ignore[override]
        if not fullname.startswith("trainer.") or current_name(fullname) is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):  # type: ignore[override]
        new = current_name(spec.name)
        warnings.warn(f"{spec.name} is now {new}", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module) -> None:  # type: ignore[override]
        """Nothing: the module ran under its new name."""

    def get_code(self, fullname):
        """For ``python -m OLD``: the new module's code (runpy runs it as ``__main__``)."""
        new = current_name(fullname)
        warnings.warn(f"python -m {fullname} is now python -m {new}", DeprecationWarning,
                      stacklevel=2)
        return importlib.util.find_spec(new).loader.get_code(new)

    def is_package(self, fullname) -> bool:
        spec = importlib.util.find_spec(current_name(fullname))
        return spec is not None and spec.submodule_search_locations is not None


def install() -> None:
    """Put the aliases first on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Aliases) for f in sys.meta_path):
        sys.meta_path.insert(0, _Aliases())
