"""A trained encoder on disk: `encoder.json` (spec, file names, content hashes) beside
safetensors weights. This is what `pinfactory train` writes and `pinfactory export` and the
policy server read; it never holds a pickle.

Its **encoder hash** (`encoder_hash`) names the function a device computes: sha256 over the
canonical JSON (sorted keys, no spaces) of ``{"spec": <the spec's dict>, "weights": <sha256 hex
of the weights as a safetensors file>}``. The same hash comes from the run
(`EncoderFile.encoder_hash`) and from every bundle exported from it (`bundle_encoder_hash`,
whatever its profile: the bundle's ``weights.safetensors`` holds the same bytes), so a policy
server can tell a bundle of its run from another's (docs/protocol.md, "Bundle claim").

A run directory is data, confined to itself (docs/security.md, "Files"): each file entry of
``encoder.json`` must be a plain name whose real path stays inside the directory, and a
malformed ``encoder.json`` is one ValueError line naming the field.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shaders.spec import EncoderSpec
from shaders.tensorfile import file_sha256, load_tensors, save_tensors, tensors_to_bytes
from shaders.weights import check_weights

ENCODER_MANIFEST = "encoder.json"
MAX_ENCODER_MANIFEST_BYTES = 1 << 20
ENCODER_WEIGHTS = "encoder.safetensors"
HEAD_WEIGHTS = "head.safetensors"


def encoder_hash(spec: EncoderSpec, weights: dict[str, np.ndarray]) -> str:
    """The encoder hash of ``spec`` with ``weights`` (64 hex digits; the module docstring)."""
    blob = tensors_to_bytes(check_weights(spec, weights))
    return _encoder_hash(spec, hashlib.sha256(blob).hexdigest())


def _encoder_hash(spec: EncoderSpec, weights_sha256: str) -> str:
    text = json.dumps({"spec": spec.to_dict(), "weights": weights_sha256}, sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def bundle_encoder_hash(manifest: dict[str, Any]) -> str | None:
    """The encoder hash of a bundle's (verified) manifest: its ``encoder`` spec and the sha256
    its ``files`` list for its ``weights`` file; None for a bundle without a weights file."""
    weights = manifest.get("weights")
    digest = (manifest.get("files") or {}).get(weights) if isinstance(weights, str) else None
    if not isinstance(digest, str):
        return None
    return _encoder_hash(EncoderSpec.from_dict(manifest["encoder"]), digest)


@dataclass
class EncoderFile:
    """Spec, encoder weights, optional head weights and free-form training metadata."""

    spec: EncoderSpec
    weights: dict[str, np.ndarray]
    head: dict[str, np.ndarray] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def encoder_hash(self) -> str:
        """The encoder hash of the spec and weights (`encoder_hash`): a bundle exported from
        this file has the same."""
        return encoder_hash(self.spec, self.weights)

    def save(self, directory: str | Path) -> Path:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        manifest: dict[str, Any] = {
            "spec": self.spec.to_dict(),
            "weights": {"file": ENCODER_WEIGHTS,
                        "sha256": save_tensors(d / ENCODER_WEIGHTS, self.weights)},
            "metadata": self.metadata,
        }
        if self.head is not None:
            manifest["head"] = {"file": HEAD_WEIGHTS,
                                "sha256": save_tensors(d / HEAD_WEIGHTS, self.head)}
        path = d / ENCODER_MANIFEST
        path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, directory: str | Path) -> EncoderFile:
        """Load and verify: hashes must match and weight shapes must match the spec."""
        d = Path(directory)
        path = d / ENCODER_MANIFEST if d.is_dir() else d
        d = path.parent
        if not path.exists():
            raise FileNotFoundError(f"{path}: no encoder manifest (run `pinfactory train` first)")
        root = os.path.realpath(d)
        if os.path.commonpath([os.path.realpath(path), root]) != root:
            raise ValueError(f"{path}: resolves to {os.path.realpath(path)}, outside the run "
                             f"directory {root}")
        if not path.is_file():
            raise ValueError(f"{path}: not a regular file")
        if path.stat().st_size > MAX_ENCODER_MANIFEST_BYTES:
            raise ValueError(f"{path}: {path.stat().st_size} bytes, over the limit of "
                             f"{MAX_ENCODER_MANIFEST_BYTES} bytes")
        try:
            manifest = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(manifest, dict):
            raise ValueError(f"{path}: must be a JSON object")
        for key in ("spec", "weights"):
            if key not in manifest:
                raise ValueError(f"{path}: missing key {key!r}")
        try:
            spec = EncoderSpec.from_dict(manifest["spec"])
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            why = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
            raise ValueError(f"{path}: spec is malformed ({why})") from None

        def verified(key: str) -> dict[str, np.ndarray]:
            entry = manifest[key]
            if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) \
                    or not isinstance(entry.get("sha256"), str):
                raise ValueError(f"{path}: {key} must be an object with a file name and a "
                                 "sha256")
            name = entry["file"]
            if not name or Path(name).name != name or name in (".", ".."):
                raise ValueError(f"{path}: {key}.file {name!r} must be a plain file name in "
                                 "the run directory")
            file = d / name
            real = os.path.realpath(file)
            if os.path.commonpath([real, root]) != root:
                raise ValueError(f"{path}: {key}.file {name!r} resolves to {real}, outside "
                                 f"the run directory {root}")
            if not file.exists():
                raise FileNotFoundError(f"{file}: listed in {path.name} but missing")
            if not file.is_file():
                raise ValueError(f"{file}: listed in {path.name} but not a regular file")
            digest = file_sha256(file)
            if digest != entry["sha256"]:
                raise ValueError(f"{file}: sha256 {digest[:12]}… does not match "
                                 f"{path.name}'s {entry['sha256'][:12]}…")
            return load_tensors(file)

        weights = check_weights(spec, verified("weights"))
        head = verified("head") if "head" in manifest else None
        metadata = manifest.get("metadata", {})
        if not isinstance(metadata, dict):
            raise ValueError(f"{path}: metadata must be an object")
        return cls(spec, weights, head, metadata)
