"""Shipped encoders and codec bases load only when their hash matches the manifest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ugv_client.artifacts_loader import ModelArtifactError, load_encoder, load_role_codec
from ugv_client.encoder import OnboardEncoder
from ugvedge.artifacts import ArtifactStore
from ugvedge.codec import LsaCodec
from ugvedge.config import Settings, load_settings


@pytest.fixture()
def settings() -> Settings:
    return load_settings()


def _register_encoder(settings: Settings, models: Path, role: str, trained: bool) -> Path:
    enc = OnboardEncoder.untrained(settings, role)
    enc.trained = trained  # a checkpoint carries the flag; here only the loader's checks matter
    path = enc.save(models / f"encoder_{role}.pt")
    ArtifactStore(models).register(f"encoder_{role}", path, kind="encoder")
    return path


def _tamper(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_encoder_loads_verified_and_tampered_is_refused(settings: Settings, tmp_path: Path) -> None:
    path = _register_encoder(settings, tmp_path, "front", trained=True)
    enc = load_encoder(settings, "front", models_dir=tmp_path)
    assert enc.role == "front" and enc.trained
    _tamper(path)
    with pytest.raises(ModelArtifactError, match="sha256"):
        load_encoder(settings, "front", models_dir=tmp_path)


def test_encoder_missing_untrained_or_wrong_role_is_refused(
    settings: Settings, tmp_path: Path
) -> None:
    with pytest.raises(ModelArtifactError, match="not registered"):
        load_encoder(settings, "rear", models_dir=tmp_path)
    _register_encoder(settings, tmp_path, "rear", trained=False)
    with pytest.raises(ModelArtifactError, match="untrained"):
        load_encoder(settings, "rear", models_dir=tmp_path)
    # the rear checkpoint registered under the front's name
    store = ArtifactStore(tmp_path)
    store.register("encoder_front", tmp_path / "encoder_rear.pt", kind="encoder")
    with pytest.raises(ModelArtifactError, match="asked for 'front'"):
        load_encoder(settings, "front", models_dir=tmp_path)


def test_codec_loads_verified_and_tampered_is_refused(settings: Settings, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    codec = LsaCodec.fit(rng.random((50, 128)))
    path = codec.save(tmp_path / "codec_lsa_rear.npz")
    ArtifactStore(tmp_path).register("codec_lsa_rear", path, kind="codec")
    assert load_role_codec(settings, "rear", models_dir=tmp_path).version == codec.version
    with pytest.raises(ModelArtifactError, match="not registered"):
        load_role_codec(settings, "rear", codec_id="prefix", models_dir=tmp_path)
    _tamper(path)
    with pytest.raises(ModelArtifactError, match="was modified"):
        load_role_codec(settings, "rear", models_dir=tmp_path)
