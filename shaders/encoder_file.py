"""A trained encoder on disk: `encoder.json` (spec, file names, content hashes) beside
safetensors weights. This is what `pinfactory train` writes and `pinfactory export` and the
policy server read; it never holds a pickle.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shaders.spec import EncoderSpec
from shaders.tensorfile import file_sha256, load_tensors, save_tensors
from shaders.weights import check_weights

ENCODER_MANIFEST = "encoder.json"
ENCODER_WEIGHTS = "encoder.safetensors"
HEAD_WEIGHTS = "head.safetensors"


@dataclass
class EncoderFile:
    """Spec, encoder weights, optional head weights and free-form training metadata."""

    spec: EncoderSpec
    weights: dict[str, np.ndarray]
    head: dict[str, np.ndarray] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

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
        manifest = json.loads(path.read_text())
        spec = EncoderSpec.from_dict(manifest["spec"])

        def verified(entry: dict[str, str]) -> dict[str, np.ndarray]:
            file = d / entry["file"]
            if not file.exists():
                raise FileNotFoundError(f"{file}: listed in {path.name} but missing")
            digest = file_sha256(file)
            if digest != entry["sha256"]:
                raise ValueError(f"{file}: sha256 {digest[:12]}… does not match "
                                 f"{path.name}'s {entry['sha256'][:12]}…")
            return load_tensors(file)

        weights = check_weights(spec, verified(manifest["weights"]))
        head = verified(manifest["head"]) if "head" in manifest else None
        return cls(spec, weights, head, manifest.get("metadata", {}))
