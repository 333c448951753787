"""SB3 policies as data: ``NAME.json`` (the architecture) beside ``NAME.safetensors`` (weights).

Stable-Baselines3's own ``NAME.zip`` keeps its ``data`` fields as cloudpickle, so loading one
runs whatever code its author put there. Every pinfactory loader (``serve``, graph units,
CALF policies, distillation and synthesis teachers, ``calf train --init-from``) reads the two
files here instead and rebuilds the policy as SB3's own ``BasePolicy.load`` does, minus the
pickle: the policy class and the features extractor named in the JSON (checked against the
packages allowed to provide them) are constructed with the saved spaces and keyword
arguments, then the safetensors weights are loaded into them. A ``.zip`` is opened only when
the caller says the user trusts it (``--trust-pickle``); otherwise the one-line refusal says
how to convert it (``pinfactory convert``).

Files for a policy saved at ``P`` (a ``.zip``, ``.json`` or ``.safetensors`` path, or its stem;
a directory means its ``model``):

``P.json``
    ``format`` ("pinfactory-policy"), ``version`` (1), ``algorithm`` (the SB3 class name, as
    "PPO"), ``policy_class`` ("module:QualName"), ``policy`` (the policy's constructor
    arguments: ``observation_space``, ``action_space``, ``net_arch``, ``activation_fn``,
    ``features_extractor_class``, ``features_extractor_kwargs``, ``normalize_images``, ...;
    spaces as ``{"__space__": kind, ...}``, classes as ``{"__class__": "module:QualName"}``),
    ``num_timesteps``.
``P.safetensors``
    The policy's ``state_dict`` (tensors shared between modules stored once).
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "pinfactory-policy"
VERSION = 1
MAX_MANIFEST_BYTES = 16 << 20
# packages a saved policy may name classes from (each class also checked against its role)
ALLOWED_PACKAGES = ("stable_baselines3", "sb3_contrib", "torch", "trainer")
SUFFIXES = (".zip", ".json", ".safetensors")


class PickleRefused(ValueError):
    """A loader met an SB3 ``.zip`` (a pickle) without ``trust_pickle``."""


def policy_files(path: str | Path) -> tuple[Path, Path, Path]:
    """``(manifest, weights, zip)`` of the policy at ``path`` (see the module docstring)."""
    p = Path(path)
    if p.is_dir():
        p = p / "model"
    elif p.suffix in SUFFIXES:
        p = p.with_suffix("")
    return (p.with_name(p.name + ".json"), p.with_name(p.name + ".safetensors"),
            p.with_name(p.name + ".zip"))


def refusal(zip_path: Path) -> str:
    """The one line a loader answers an SB3 ``.zip`` with when pickles are not trusted."""
    return (f"{zip_path}: an SB3 .zip keeps its data as cloudpickle, which runs code when "
            f"loaded; if you trust its origin pass --trust-pickle, or convert it once with "
            f"'pinfactory convert {zip_path} --trust-pickle'")


# ------------------------------------------------------------------------------------ saving


def save_policy(model: Any, path: str | Path) -> Path:
    """Write ``model``'s policy (an SB3 algorithm or a `SavedPolicy`) as ``P.json`` and
    ``P.safetensors`` (`policy_files`); returns the manifest's path."""
    from safetensors.torch import save_model

    manifest, weights, _ = policy_files(path)
    manifest.parent.mkdir(parents=True, exist_ok=True)
    policy = model.policy
    params = dict(policy._get_constructor_parameters())
    params.pop("lr_schedule", None)  # a function; the optimizer is not restored
    doc = {"format": FORMAT, "version": VERSION,
           "algorithm": getattr(model, "algorithm", type(model).__name__),
           "policy_class": _class_name(type(policy)), "policy": _encode(params),
           "num_timesteps": int(getattr(model, "num_timesteps", 0))}
    save_model(policy, str(weights))
    manifest.write_text(json.dumps(doc, indent=1) + "\n")
    return manifest


# ----------------------------------------------------------------------------------- loading


class SavedPolicy:
    """An SB3 policy rebuilt from its JSON and safetensors: the parts of an SB3 algorithm that
    acting needs (``policy``, the spaces, ``predict``), without the pickle."""

    def __init__(self, policy: Any, algorithm: str, num_timesteps: int = 0) -> None:
        self.policy = policy
        self.algorithm = algorithm
        self.num_timesteps = num_timesteps
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """As SB3's ``BaseAlgorithm.predict`` (DQN's exploration draws left out)."""
        return self.policy.predict(observation, state, episode_start, deterministic)


def load_policy(path: str | Path, *, trust_pickle: bool = False,
                algo: str | Any = "PPO") -> Any:
    """The policy at ``path`` (a run directory, ``P.json``, ``P.safetensors`` or ``P.zip``).

    Reads ``P.json`` and ``P.safetensors`` when they exist. Otherwise a ``P.zip`` is loaded
    with SB3 (``algo``: its class, or the name of one) only with ``trust_pickle``, and refused
    in one line (`PickleRefused`) without. Malformed files are one ``ValueError`` line.
    """
    manifest, weights, zip_path = policy_files(path)
    if manifest.is_file():
        return _load_saved(manifest, weights)
    if zip_path.is_file():
        if not trust_pickle:
            raise PickleRefused(refusal(zip_path))
        sb3_class = algo if isinstance(algo, type) else algorithm_class(str(algo))
        try:
            return sb3_class.load(str(zip_path), device="cpu")  # trusted: --trust-pickle
        except Exception as exc:  # noqa: BLE001 - SB3 raises whatever its zip reader meets
            raise ValueError(f"{zip_path}: not a Stable-Baselines3 {sb3_class.__name__} model "
                             f"({type(exc).__name__}: {exc})") from None
    raise FileNotFoundError(f"{manifest}: no such policy file")


def saved_spaces(path: str | Path, *, trust_pickle: bool = False) -> dict[str, Any]:
    """``{"observation_space", "action_space"}`` of the policy at ``path``, weights unread."""
    manifest, _, zip_path = policy_files(path)
    if manifest.is_file():
        params = _decode(_read_manifest(manifest)["policy"], manifest)
        return {k: params.get(k) for k in ("observation_space", "action_space")}
    if zip_path.is_file():
        if not trust_pickle:
            raise PickleRefused(refusal(zip_path))
        model = load_policy(zip_path, trust_pickle=True)
        return {"observation_space": model.observation_space,
                "action_space": model.action_space}
    raise FileNotFoundError(f"{manifest}: no such policy file")


def has_policy(path: str | Path) -> bool:
    """Whether ``path`` holds a policy's JSON and safetensors."""
    manifest, weights, _ = policy_files(path)
    return manifest.is_file() and weights.is_file()


def run_bundle(run: str | Path, profile: str = "llvmpipe", preprocess: Any = None) -> Any:
    """The run's encoder compiled to a GLSL bundle (`shaders.bundle.Bundle`) for ``profile``,
    on the preprocess it trained on (its encoder.json's ``metadata.preprocess``; nearest and
    the whole frame when it has none), as `pinfactory export` writes it; or on
    ``preprocess`` (a `shaders.preprocess.Preprocess`) where the device's window holds the
    task's picture elsewhere."""
    from shaders.compiler import compile_encoder
    from shaders.encoder_file import EncoderFile
    from shaders.preprocess import Preprocess

    saved = EncoderFile.load(run)
    if preprocess is None:
        try:
            preprocess = Preprocess.from_dict(saved.metadata.get("preprocess"))
        except ValueError as exc:
            raise ValueError(f"{run}: {exc}") from None
    return compile_encoder(saved.spec, saved.weights, profile, preprocess=preprocess)


def load_weights(policy: Any, path: str | Path) -> None:
    """Load the safetensors weights of the policy at ``path`` into ``policy`` (one line when
    the shapes or names differ)."""
    from safetensors.torch import load_model

    manifest, weights, zip_path = policy_files(path)
    if not weights.is_file():
        if zip_path.is_file():
            raise PickleRefused(refusal(zip_path))
        raise FileNotFoundError(f"{weights}: no such weights file")
    _confined(weights, manifest.parent)
    try:
        load_model(policy, str(weights), strict=True, device="cpu")
    except (RuntimeError, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{weights}: does not fit the policy ({first})") from None


def algorithm_class(name: str) -> Any:
    """The SB3 (or sb3_contrib) algorithm class called ``name`` ("ppo" and "PPO" alike)."""
    import sb3_contrib
    import stable_baselines3

    if name.lower() in ("ppo", "a2c", "dqn", "sac", "ddpg", "td3"):
        name = name.upper()
    for module in (stable_baselines3, sb3_contrib):
        if hasattr(module, name):
            return getattr(module, name)
    raise ValueError(f"algo={name!r} is not a Stable-Baselines3 or sb3_contrib algorithm")


def _load_saved(manifest: Path, weights: Path) -> SavedPolicy:
    from stable_baselines3.common.policies import BasePolicy

    doc = _read_manifest(manifest)
    policy_class = _resolve(doc.get("policy_class"), BasePolicy, manifest)
    params = _decode(doc["policy"], manifest)
    if not isinstance(params, dict):
        raise ValueError(f"{manifest}: 'policy' is not a table of constructor arguments")
    try:
        policy = policy_class(lr_schedule=_constant_schedule, **params)
    except Exception as exc:  # noqa: BLE001 - any constructor failure is a bad manifest
        raise ValueError(f"{manifest}: cannot rebuild {doc['policy_class']} "
                         f"({type(exc).__name__}: {exc})") from None
    load_weights(policy, weights)
    policy.set_training_mode(False)
    return SavedPolicy(policy, str(doc.get("algorithm", "")), int(doc.get("num_timesteps", 0)))


def read_format_json(path: Path, fmt: str, version: int, what: str,
                     max_bytes: int = MAX_MANIFEST_BYTES) -> dict[str, Any]:
    """A JSON document of ``format`` `fmt` and `version` (a run's policy manifest, a
    checkpoint's training state), size-capped and checked; one ValueError line otherwise."""
    if path.stat().st_size > max_bytes:
        raise ValueError(f"{path}: larger than {max_bytes >> 20} MiB")
    try:
        doc = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise ValueError(f"{path}: not {what} (format {fmt!r})")
    if doc.get("version") != version:
        raise ValueError(f"{path}: version {doc.get('version')!r}, this pinfactory reads "
                         f"{version}")
    return doc


def _read_manifest(manifest: Path) -> dict[str, Any]:
    doc = read_format_json(manifest, FORMAT, VERSION, "a policy file")
    if "policy" not in doc or "policy_class" not in doc:
        raise ValueError(f"{manifest}: needs 'policy_class' and 'policy'")
    return doc


def _confined(path: Path, directory: Path) -> None:
    if not path.resolve().is_relative_to(directory.resolve()):
        raise ValueError(f"{path}: points outside {directory}")


def _constant_schedule(_: float) -> float:
    return 0.0


# ------------------------------------------------------------------------ JSON of arguments


def _class_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _resolve(name: Any, base: type, manifest: Path) -> type:
    """The class ``"module:QualName"`` names, if an allowed package holds it and it is a
    ``base``; the module is imported, nothing from the file is run."""
    if not isinstance(name, str) or ":" not in name:
        raise ValueError(f"{manifest}: class {name!r} is not 'module:QualName'")
    module_name, _, qualname = name.partition(":")
    if module_name.split(".")[0] not in ALLOWED_PACKAGES:
        raise ValueError(f"{manifest}: class {name!r} is outside "
                         f"{', '.join(ALLOWED_PACKAGES)}")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError):
        raise ValueError(f"{manifest}: class {name!r} not found") from None
    if not isinstance(obj, type) or not issubclass(obj, base):
        raise ValueError(f"{manifest}: {name!r} is not a {base.__name__}")
    return obj


def _class_base(key: str) -> type:
    """What a class argument called ``key`` must derive from."""
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    if "optimizer" in key:
        return torch.optim.Optimizer
    if "extractor" in key:
        return BaseFeaturesExtractor
    return torch.nn.Module  # activation functions and other layers


def _encode(value: Any, key: str = "") -> Any:
    import gymnasium as gym

    from shaders.spec import EncoderSpec

    if isinstance(value, gym.spaces.Space):
        return {"__space__": _encode_space(value)}
    if isinstance(value, type):
        return {"__class__": _class_name(value)}
    if isinstance(value, EncoderSpec):
        return value.to_dict()
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"{key}: a table with non-string keys cannot be saved as JSON")
        return {k: _encode(v, k) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encode(v, key) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"policy argument {key!r} ({type(value).__name__}) cannot be saved as JSON")


def _decode(value: Any, manifest: Path, key: str = "") -> Any:
    if isinstance(value, dict):
        if set(value) == {"__space__"}:
            return _decode_space(value["__space__"], manifest)
        if set(value) == {"__class__"}:
            return _resolve(value["__class__"], _class_base(key), manifest)
        return {k: _decode(v, manifest, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v, manifest, key) for v in value]
    return value


def _bound(a: np.ndarray) -> Any:
    """A Box bound as one number where every entry is the same, else a nested list."""
    flat = a.reshape(-1)
    if flat.size and np.all(flat == flat[0]):
        return flat[0].item()
    return a.tolist()


def _encode_space(space: Any) -> dict[str, Any]:
    import gymnasium as gym

    if isinstance(space, gym.spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": space.dtype.name,
                "low": _bound(space.low), "high": _bound(space.high)}
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist(),
                "start": space.start.tolist()}
    if isinstance(space, gym.spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": {k: _encode_space(s) for k, s in space.spaces.items()}}
    if isinstance(space, gym.spaces.Tuple):
        return {"type": "Tuple", "spaces": [_encode_space(s) for s in space.spaces]}
    raise TypeError(f"{type(space).__name__}: a space this file format does not describe")


def _decode_space(doc: Any, manifest: Path) -> Any:
    import gymnasium as gym

    try:
        kind = doc["type"]
        if kind == "Box":
            dtype = np.dtype(doc["dtype"])
            if dtype.kind not in "uifb":
                raise ValueError(f"dtype {doc['dtype']!r}")
            shape = tuple(int(n) for n in doc["shape"])
            low, high = (np.broadcast_to(np.asarray(doc[k], dtype), shape)
                         for k in ("low", "high"))
            return gym.spaces.Box(low, high, shape, dtype)
        if kind == "Discrete":
            return gym.spaces.Discrete(int(doc["n"]), start=int(doc.get("start", 0)))
        if kind == "MultiDiscrete":
            return gym.spaces.MultiDiscrete(doc["nvec"], start=doc.get("start"))
        if kind == "MultiBinary":
            return gym.spaces.MultiBinary(doc["n"])
        if kind == "Dict":
            return gym.spaces.Dict({k: _decode_space(s, manifest)
                                    for k, s in doc["spaces"].items()})
        if kind == "Tuple":
            return gym.spaces.Tuple([_decode_space(s, manifest) for s in doc["spaces"]])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{manifest}: bad space {doc!r:.80} ({exc})") from None
    raise ValueError(f"{manifest}: unknown space type {doc.get('type')!r}")
