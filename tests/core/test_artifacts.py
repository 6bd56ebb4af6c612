"""ArtifactStore: manifest with SHA-256 per file, tamper and missing-file detection."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ugvedge.artifacts import ArtifactError, ArtifactStore, sha256_file


@pytest.fixture
def store(tmp_path: Path) -> ArtifactStore:
    models = tmp_path / "models"
    (models / "policies").mkdir(parents=True)
    (models / "policies" / "pi1.zip").write_bytes(b"policy bytes")
    (models / "codec_front.npz").write_bytes(b"codec bytes")
    return ArtifactStore(models)


def test_register_and_verify(store: ArtifactStore) -> None:
    entry = store.register(
        "pi1",
        store.models_dir / "policies" / "pi1.zip",
        "policy",
        {"seed": 3, "command": "ugvedge train phase1"},
    )
    store.register("codec_front", "codec_front.npz", "codec", {})
    assert entry["path"] == "policies/pi1.zip" and entry["bytes"] == 12
    assert entry["sha256"] == sha256_file(store.models_dir / "policies" / "pi1.zip")
    assert store.path("pi1") == store.models_dir / "policies" / "pi1.zip"
    assert store.meta("pi1")["seed"] == 3 and store.names() == ["codec_front", "pi1"]
    on_disk = json.loads(store.manifest_path.read_text())
    assert on_disk["artifacts"]["pi1"]["kind"] == "policy"
    assert store.verify_all() == {}
    assert not list(store.models_dir.glob(".manifest*"))  # no temp or lock files left


def test_tamper_detected(store: ArtifactStore) -> None:
    p = store.models_dir / "policies" / "pi1.zip"
    store.register("pi1", p, "policy")
    p.write_bytes(b"policy bytez")  # same size, different content
    with pytest.raises(ArtifactError, match="was modified"):
        store.path("pi1")
    assert "pi1" in store.verify_all()
    store.register("pi1", p, "policy")  # re-registering accepts the new content
    assert store.path("pi1") == p


def test_missing_and_unknown(store: ArtifactStore) -> None:
    p = store.models_dir / "codec_front.npz"
    store.register("codec_front", p, "codec")
    p.unlink()
    with pytest.raises(ArtifactError, match="is missing"):
        store.path("codec_front")
    with pytest.raises(ArtifactError, match="not registered.*known: codec_front"):
        store.path("pi3")
    with pytest.raises(ArtifactError, match="does not exist"):
        store.register("x", store.models_dir / "nope.bin", "other")


def test_outside_file_and_bad_manifest(store: ArtifactStore, tmp_path: Path) -> None:
    outside = tmp_path / "elsewhere.bin"
    outside.write_bytes(b"x")
    with pytest.raises(ArtifactError, match="must live inside"):
        store.register("x", outside, "other")
    with pytest.raises(TypeError):
        store.register("x", store.models_dir / "codec_front.npz", "codec", {"bad": object()})
    store.manifest_path.write_text("{not json")
    with pytest.raises(ArtifactError, match="cannot read"):
        store.manifest()


def test_empty_store(tmp_path: Path) -> None:
    s = ArtifactStore(tmp_path / "none")
    assert s.manifest() == {"artifacts": {}} and s.names() == [] and not s.has("pi1")
