"""Encoder bundles: `manifest.json` plus the `.glsl` files (and weights for the CPU fallback).

Every file's sha256 is listed in the manifest, and the manifest carries a content hash over its
own canonical JSON, so a bundle with an edited, missing or unknown file is refused before any GL
call, naming the file.

A bundle is data, confined to its directory (docs/security.md, "Files"): :meth:`Bundle.load`
reads only regular files whose real path is inside the bundle's real directory (a symbolic
link out of it, to ``/etc/passwd`` say, is refused), refuses any entry of the directory the
manifest does not list, and reads no file past its size limit (``MAX_MANIFEST_BYTES``;
:func:`shader_limit` from the manifest's profile for ``.glsl`` files; ``MAX_FILE_BYTES`` for
the rest). Every malformed bundle is one :class:`BundleError` line naming the file, the field
or the limit; past the files, the manifest's fields are checked by
:meth:`shaders.manifest.BundleManifest.from_dict`, the typed form every executor reads.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shaders.manifest import BUNDLE_SCHEMA_VERSION as BUNDLE_SCHEMA_VERSION  # its home
from shaders.manifest import READABLE_SCHEMA_VERSIONS, BundleManifest, ManifestError

MANIFEST = "manifest.json"
MAX_MANIFEST_BYTES = 1 << 20  # the largest compiled manifest is a few KiB
MAX_FILE_BYTES = 64 << 20  # weights and other non-shader files
SHADER_BASE_BYTES = 64 << 10  # a pass's fixed text (uniforms, helpers) ...
SHADER_BYTES_PER_SAMPLE = 2 << 10  # ... plus its samples, whose weights are literals
_SHA256 = re.compile(r"[0-9a-f]{64}")


class BundleError(ValueError):
    """A bundle that must not be loaded; the message is one line naming file and field."""


def shader_limit(profile_name: object) -> int:
    """The size limit of one ``.glsl`` file for a bundle compiled for ``profile_name``: a
    fixed part plus ``SHADER_BYTES_PER_SAMPLE`` per texture sample the profile allows a pass
    (an unknown profile gets the largest known one's limit)."""
    from shaders.profiles import PROFILES

    profile = PROFILES.get(profile_name) if isinstance(profile_name, str) else None
    samples = profile.max_samples if profile else max(p.max_samples for p in PROFILES.values())
    return SHADER_BASE_BYTES + SHADER_BYTES_PER_SAMPLE * samples


def _read_confined(root: Path, name: str, limit: int, what: str) -> bytes:
    """The bytes of ``root/name``, a regular file inside ``root`` (``root`` is a real path) of
    at most ``limit`` bytes; BundleError otherwise."""
    path = root / name
    real = os.path.realpath(path)
    if os.path.commonpath([real, str(root)]) != str(root):
        raise BundleError(f"{path}: {what} a link to {real}, outside the bundle directory "
                          f"{root} (a bundle is confined to its directory)")
    try:
        fd = os.open(real, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise BundleError(f"{path}: {what} missing") from None
    except OSError as exc:
        raise BundleError(f"{path}: {what} unreadable ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
            raise BundleError(f"{path}: {what} {kind}")
        if st.st_size > limit:
            raise BundleError(f"{path}: {what} {st.st_size} bytes, over the limit of "
                              f"{limit} bytes")
        with os.fdopen(os.dup(fd), "rb") as fh:
            data = fh.read(limit + 1)
        if len(data) > limit:
            raise BundleError(f"{path}: {what} over the limit of {limit} bytes")
        return data
    finally:
        os.close(fd)


def _check_manifest(path: Path, manifest: object) -> dict[str, Any]:
    """The manifest's shape the loader and the executors rely on, one line per fault."""
    if not isinstance(manifest, dict):
        raise BundleError(f"{path}: the manifest must be a JSON object, not "
                          f"{type(manifest).__name__}")
    version = manifest.get("schema_version")
    if version not in READABLE_SCHEMA_VERSIONS:
        known = ", ".join(str(v) for v in READABLE_SCHEMA_VERSIONS)
        raise BundleError(f"{path}: schema_version {version!r} is unknown; this version "
                          f"reads {known}")
    for key in ("files", "passes", "content_hash"):
        if key not in manifest:
            raise BundleError(f"{path}: missing key {key!r}")
    files = manifest["files"]
    if not isinstance(files, dict) or not files:
        raise BundleError(f"{path}: files must be a non-empty object of name -> sha256")
    for name, digest in files.items():
        if (not name or Path(name).name != name or name in (".", "..") or "\\" in name
                or name == MANIFEST):
            raise BundleError(f"{path}: file name {name!r} must be a plain name in the bundle "
                              "directory (no directory part, not the manifest)")
        if not isinstance(digest, str) or not _SHA256.fullmatch(digest):
            raise BundleError(f"{path}: files[{name!r}] must be a sha256 in hex, not "
                              f"{digest!r:.80}")
    passes = manifest["passes"]
    if not isinstance(passes, list):
        raise BundleError(f"{path}: passes must be a list, not {type(passes).__name__}")
    for i, step in enumerate(passes):
        shader = step.get("shader") if isinstance(step, dict) else None
        if not isinstance(shader, str) or shader not in files:
            raise BundleError(f"{path}: passes[{i}].shader {shader!r} is not a listed file")
    for key in ("vertex_shader", "weights"):
        if key in manifest and manifest[key] not in files:
            raise BundleError(f"{path}: {key} {manifest[key]!r} is not a listed file")
    return manifest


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

    def parsed_manifest(self) -> BundleManifest:
        """The manifest as typed values (`shaders.manifest`), checked; what executors read."""
        return BundleManifest.from_dict(self.manifest)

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
        """Read and verify a bundle directory; every error is one BundleError line (a
        ValueError) naming the offending file, field or limit.

        Only regular files inside the directory are read (symbolic links out of it are
        refused), an entry the manifest does not list is refused, and each file is read up to
        its size limit only (see the module docstring)."""
        d = Path(directory)
        if not d.is_dir():
            if not d.exists():
                raise BundleError(f"{d / MANIFEST}: bundle manifest not found (no directory {d})")
            raise BundleError(f"{d}: a bundle is a directory (with {MANIFEST}), not a file")
        root = Path(os.path.realpath(d))
        path = d / MANIFEST
        if not os.path.lexists(path):
            raise BundleError(f"{path}: bundle manifest not found")
        raw = _read_confined(root, MANIFEST, MAX_MANIFEST_BYTES, "the manifest is")
        try:
            manifest = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise BundleError(f"{path}: not UTF-8 text") from None
        except json.JSONDecodeError as exc:
            raise BundleError(f"{path}: not valid JSON ({exc})") from None
        manifest = _check_manifest(path, manifest)
        if manifest.get("content_hash") != content_hash(manifest):
            raise BundleError(f"{path}: content_hash does not match the manifest (edited?)")
        try:
            BundleManifest.from_dict(manifest)
        except ManifestError as exc:
            raise BundleError(f"{path}: {exc}") from None
        listed = manifest["files"]
        unlisted = sorted(set(os.listdir(root)) - set(listed) - {MANIFEST})
        if unlisted:
            raise BundleError(f"{d / unlisted[0]}: not listed in the manifest's files (a bundle "
                              f"holds only its listed files; {len(unlisted)} unlisted)")
        glsl_limit = shader_limit(manifest.get("profile"))
        files: dict[str, bytes] = {}
        for name, digest in listed.items():
            limit = glsl_limit if name.endswith(".glsl") else MAX_FILE_BYTES
            data = _read_confined(root, name, limit, "listed in the manifest but")
            if hashlib.sha256(data).hexdigest() != digest:
                raise BundleError(f"{d / name}: sha256 does not match the manifest (edited?)")
            files[name] = data
        return cls(manifest, files)
