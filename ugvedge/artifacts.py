"""Shipped artifacts (encoder, codec bases, policies) under models/ with a SHA-256 manifest.

``models/manifest.json``: {"artifacts": {name: {"path", "sha256", "kind", "meta", "bytes"}}},
paths relative to the models directory. ``path(name)`` verifies the hash on every call, so a
loader never runs a file that differs from what was registered (trained, measured, committed).
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ugvedge.config import ROLES, Settings

MANIFEST_NAME = "manifest.json"


def encoder_artifact_name(role: str) -> str:
    """Name of a role's on-board encoder artifact (``encoder_front``, ``encoder_rear``)."""
    _check_role(role)
    return f"encoder_{role}"


def codec_artifact_name(settings: Settings, role: str, codec_id: str | None = None) -> str:
    """Name of a role's codec basis: the ``settings.edge.codec_artifact`` template (e.g.
    ``codec_lsa_front``) for ``codec_id`` (default: settings.codec.codec)."""
    _check_role(role)
    return settings.edge.codec_artifact.format(codec=codec_id or settings.codec.codec, role=role)


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")


class ArtifactError(RuntimeError):
    """A missing, unregistered or tampered artifact, or an unreadable manifest."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class ArtifactStore:
    """Read and register the artifacts of one models directory."""

    def __init__(self, models_dir: str | Path) -> None:
        self.models_dir = Path(models_dir)
        self.manifest_path = self.models_dir / MANIFEST_NAME

    # -- reading -----------------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        """The manifest as a dict (a copy); an empty one if the file does not exist yet."""
        if not self.manifest_path.is_file():
            return {"artifacts": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except (OSError, ValueError) as exc:
            raise ArtifactError(f"cannot read {self.manifest_path}: {exc}") from exc
        if not isinstance(data, dict) or not isinstance(data.get("artifacts"), dict):
            raise ArtifactError(f"{self.manifest_path}: expected an object with an 'artifacts' map")
        return copy.deepcopy(data)

    def names(self) -> list[str]:
        return sorted(self.manifest()["artifacts"])

    def has(self, name: str) -> bool:
        return name in self.manifest()["artifacts"]

    def entry(self, name: str) -> dict[str, Any]:
        artifacts = self.manifest()["artifacts"]
        if name not in artifacts:
            known = ", ".join(sorted(artifacts)) or "none"
            raise ArtifactError(
                f"artifact {name!r} is not registered in {self.manifest_path} (known: {known})"
            )
        entry: dict[str, Any] = artifacts[name]
        return entry

    def path(self, name: str) -> Path:
        """The verified file of artifact ``name``; ArtifactError if missing or its SHA-256
        differs from the manifest."""
        entry = self.entry(name)
        p = self.models_dir / entry["path"]
        if not p.is_file():
            raise ArtifactError(f"artifact {name!r}: file {p} is missing")
        actual = sha256_file(p)
        if actual != entry.get("sha256"):
            raise ArtifactError(
                f"artifact {name!r}: {p} has sha256 {actual[:16]}..., manifest says "
                f"{str(entry.get('sha256'))[:16]}...; the file was modified (retrain or restore it)"
            )
        return p

    def meta(self, name: str) -> dict[str, Any]:
        meta: dict[str, Any] = self.entry(name).get("meta", {})
        return meta

    def verify_all(self) -> dict[str, str]:
        """{name: problem} for every artifact that fails verification (empty = all good)."""
        problems: dict[str, str] = {}
        for name in self.names():
            try:
                self.path(name)
            except ArtifactError as exc:
                problems[name] = str(exc)
        return problems

    # -- writing -----------------------------------------------------------------------------
    def register(
        self, name: str, path: str | Path, kind: str, meta: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """Record (or replace) artifact ``name`` -> ``path`` with its current SHA-256; the
        manifest is rewritten atomically under a lock. ``path`` must lie inside the models
        directory; a relative path is taken relative to it if the file exists there, else
        relative to the working directory."""
        if not name:
            raise ArtifactError("artifact name must be non-empty")
        p = Path(path)
        if not p.is_absolute():
            p = (Path.cwd() / p) if not (self.models_dir / p).exists() else self.models_dir / p
        p = p.resolve()
        root = self.models_dir.resolve()
        try:
            rel = p.relative_to(root)
        except ValueError:
            raise ArtifactError(f"artifact file {p} must live inside {root}") from None
        if not p.is_file():
            raise ArtifactError(f"artifact file {p} does not exist")
        entry = {
            "path": rel.as_posix(),
            "sha256": sha256_file(p),
            "bytes": p.stat().st_size,
            "kind": kind,
            "meta": json.loads(json.dumps(meta or {})),  # must be JSON; fail here, not on read
        }
        with self._locked():
            data = self.manifest()
            data["artifacts"][name] = entry
            data["artifacts"] = dict(sorted(data["artifacts"].items()))
            self._write(data)
        return entry

    def unregister(self, name: str) -> None:
        with self._locked():
            data = self.manifest()
            if data["artifacts"].pop(name, None) is not None:
                self._write(data)

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Exclusive lock on the models directory itself (no stray lock file to commit)."""
        self.models_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.models_dir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the lock

    def _write(self, data: dict[str, Any]) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.models_dir, prefix=".manifest.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as fh:
                json.dump(data, fh, indent=2, sort_keys=False)
                fh.write("\n")
            os.replace(tmp, self.manifest_path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
