"""Encoder bundles: `manifest.json` plus the `.glsl` files (and weights for the CPU fallback).

Every file's sha256 is listed in the manifest, and the manifest carries a content hash over its
own canonical JSON, so a bundle with an edited, missing or unknown file is refused before any GL
call, naming the file.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# 2: the manifest's `uniforms` must be set on every pass (an executor reading only 1 would
# leave them zero); 1 is still read, its passes need no uniforms.
# 3: the manifest's `preprocess` (filter, task crop window) must be applied (an executor
# reading only 2 would resize nearest, whole frame); 1 and 2 mean exactly that.
BUNDLE_SCHEMA_VERSION = 3
READABLE_SCHEMA_VERSIONS = (1, 2, 3)
MANIFEST = "manifest.json"


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def content_hash(manifest: dict[str, Any]) -> str:
    """sha256 over the manifest without its own `content_hash` field (file hashes included)."""
    body = {k: v for k, v in manifest.items() if k != "content_hash"}
    return hashlib.sha256(_canonical(body)).hexdigest()


@dataclass
class Bundle:
    """A compiled encoder in memory: the manifest and every file's bytes by name."""

    manifest: dict[str, Any]
    files: dict[str, bytes]

    @classmethod
    def create(cls, manifest: dict[str, Any], files: dict[str, bytes]) -> Bundle:
        manifest = dict(manifest)
        manifest["files"] = {name: hashlib.sha256(data).hexdigest()
                             for name, data in sorted(files.items())}
        manifest["content_hash"] = content_hash(manifest)
        return cls(manifest, dict(files))

    def text(self, name: str) -> str:
        return self.files[name].decode()

    @property
    def passes(self) -> list[dict[str, Any]]:
        return self.manifest["passes"]

    def write(self, directory: str | Path) -> Path:
        """Write the bundle; the same bundle always gives the same bytes."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        for name, data in sorted(self.files.items()):
            (d / name).write_bytes(data)
        (d / MANIFEST).write_text(json.dumps(self.manifest, indent=2, sort_keys=True) + "\n")
        return d

    @classmethod
    def load(cls, directory: str | Path) -> Bundle:
        """Read and verify a bundle directory; every error names the offending file."""
        d = Path(directory)
        path = d / MANIFEST
        if not path.exists():
            raise FileNotFoundError(f"{path}: bundle manifest not found")
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        version = manifest.get("schema_version")
        if version not in READABLE_SCHEMA_VERSIONS:
            known = ", ".join(str(v) for v in READABLE_SCHEMA_VERSIONS)
            raise ValueError(f"{path}: schema_version {version!r} is unknown; this version "
                             f"reads {known}")
        if manifest.get("content_hash") != content_hash(manifest):
            raise ValueError(f"{path}: content_hash does not match the manifest (edited?)")
        files: dict[str, bytes] = {}
        for name, digest in manifest["files"].items():
            if Path(name).name != name:
                raise ValueError(f"{path}: file name {name!r} must not contain a directory")
            fpath = d / name
            if not fpath.exists():
                raise FileNotFoundError(f"{fpath}: listed in the manifest but missing")
            data = fpath.read_bytes()
            if hashlib.sha256(data).hexdigest() != digest:
                raise ValueError(f"{fpath}: sha256 does not match the manifest (edited?)")
            files[name] = data
        return cls(manifest, files)
