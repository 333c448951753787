"""Build local units from their UnitSpec: rule callables, SB3 models, torch modules."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from device.entry_points import EntryPointError, resolve
from trainer.library.graph.graph_spec import UnitSpec
from trainer.library.graph.units import RuleUnit, SB3Unit, TorchUnit, Unit


def load_entry(entry: str) -> Any:
    """Import ``"package.module:attribute"``."""
    try:
        return resolve(entry)
    except EntryPointError as exc:
        raise ValueError(f"entry={exc}") from None
    except ImportError as exc:  # the module exists; a library it needs does not
        raise ValueError(f"entry={entry!r} cannot be loaded ({exc})") from None


def build_unit(spec: UnitSpec, base_dir: str | Path = ".", *, trust_pickle: bool = False) -> Unit:
    """The local unit ``spec`` describes; paths in options are relative to ``base_dir``.

    rule: ``entry`` is ``fn(obs, ctx)``, or a factory called with ``params`` (a table) that
    returns one; ``weights``, resolved against ``base_dir``, is passed to the factory too.
    sb3: ``path`` to a saved policy (``P.json`` + ``P.safetensors``, `trainer.library.run_files`; a
    path naming ``P.zip`` reads them too; SB3's ``P.zip`` itself, a pickle, only with
    ``trust_pickle``) and ``algo`` (PPO by default; sb3_contrib algorithms by their name; used
    only for a trusted ``.zip``). torch: ``entry`` is a module factory called with ``params``,
    ``weights`` an optional safetensors file. Any kind may name ``termination``, an entry
    ``beta(obs) -> float`` used as the unit's learned termination.
    """
    unit = _build(spec, Path(base_dir), trust_pickle)
    if "termination" in spec.options:
        unit.termination = load_entry(spec.options["termination"])
    return unit


def _build(spec: UnitSpec, base: Path, trust_pickle: bool = False) -> Unit:
    opts = spec.options
    if spec.kind == "rule":
        fn = load_entry(_required(spec, "entry"))
        if "params" in opts or "weights" in opts:
            params = dict(opts.get("params", {}))
            if "weights" in opts:
                params["weights"] = str(base / opts["weights"])
            fn = fn(**params)
        return RuleUnit(spec.name, fn)
    if spec.kind == "sb3":
        from trainer.library.run_files import load_policy

        model = load_policy(base / _required(spec, "path"), trust_pickle=trust_pickle,
                            algo=str(opts.get("algo", "PPO")))
        return SB3Unit(spec.name, model, deterministic=bool(opts.get("deterministic", True)))
    if spec.kind == "torch":
        module = load_entry(_required(spec, "entry"))(**opts.get("params", {}))
        if "weights" in opts:
            from safetensors.torch import load_file

            module.load_state_dict(load_file(str(base / opts["weights"])))
        return TorchUnit(spec.name, module, deterministic=bool(opts.get("deterministic", True)))
    raise ValueError(f"unit {spec.name!r}: kind={spec.kind!r} cannot be built locally")


def check_fits(spec: UnitSpec, base_dir: str | Path, env: Any, env_id: str, *,
               trust_pickle: bool = False) -> None:
    """Refuse an sb3 unit whose saved model observes or acts in other spaces than ``env``.

    Reads only the model's saved spaces (its JSON, no weights; a ``.zip`` only with
    ``trust_pickle``), so a misfit is one ValueError naming the
    unit, the model's shape and the environment's before any unit is built or served.
    """
    if spec.kind != "sb3":
        return
    from trainer.library.run_files import saved_spaces

    path = Path(base_dir) / _required(spec, "path")
    try:
        saved = saved_spaces(path, trust_pickle=trust_pickle)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: model not found") from None
    for what, verb in (("observation_space", "observes"), ("action_space", "acts in")):
        mine, theirs = _describe(saved.get(what)), _describe(getattr(env, what))
        if mine != theirs:
            raise ValueError(f"unit {spec.name!r}: model {path} {verb} {mine}, but {env_id} "
                             f"{'gives' if what == 'observation_space' else 'takes'} {theirs}")


def _describe(space: Any) -> str:
    """A space as its kind and shape: ``Box(84, 84, 9)``, ``Discrete(2)``, ``Dict(image: ...)``."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        return "Dict(" + ", ".join(f"{k}: {_describe(v)}" for k, v in space.spaces.items()) + ")"
    if isinstance(space, gym.spaces.Discrete):
        return f"Discrete({space.n})"
    if isinstance(space, gym.spaces.Box):
        return f"Box{tuple(space.shape)}"
    return repr(space)


def _required(spec: UnitSpec, key: str) -> Any:
    if key not in spec.options:
        raise ValueError(f"unit {spec.name!r} (kind {spec.kind}) needs {key!r}")
    return spec.options[key]
