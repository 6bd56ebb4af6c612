"""The one way the UGV side (and training/benchmarks) loads shipped encoders and codec bases.

Every load goes through ``ArtifactStore.path``, which checks the file's SHA-256 against
models/manifest.json, so an encoder or basis that differs from what was trained, measured and
registered is refused with a clear ``ModelArtifactError`` (never silently run).
"""

from __future__ import annotations

from pathlib import Path

from ugv_client.encoder import EncoderCheckpointError, OnboardEncoder
from ugvedge.artifacts import (  # the names are the core's; re-exported for the loaders' callers
    ArtifactError,
    ArtifactStore,
    codec_artifact_name,
    encoder_artifact_name,
)
from ugvedge.codec import CodecError, LsaCodec, PrefixCodec, load_codec
from ugvedge.config import Settings


class ModelArtifactError(RuntimeError):
    """A shipped encoder/codec that is missing, unregistered, tampered or of the wrong kind."""


def _store(settings: Settings, models_dir: str | Path | None) -> ArtifactStore:
    return ArtifactStore(models_dir if models_dir is not None else settings.paths.models_dir)


def load_encoder(
    settings: Settings, role: str, *, models_dir: str | Path | None = None
) -> OnboardEncoder:
    """The registered, hash-verified, trained encoder of ``role``."""
    name = encoder_artifact_name(role)
    store = _store(settings, models_dir)
    try:
        enc = OnboardEncoder.load(store.path(name), role=role)
    except (ArtifactError, EncoderCheckpointError) as exc:
        raise ModelArtifactError(
            f"encoder for role {role}: {exc} (train it with `ugvedge train encoder`)"
        ) from exc
    if not enc.trained:
        raise ModelArtifactError(f"artifact {name!r} is an untrained network; refusing to ship it")
    if enc.latent_dim != settings.codec.latent_dim:
        raise ModelArtifactError(
            f"artifact {name!r} has latent_dim {enc.latent_dim}, settings say "
            f"{settings.codec.latent_dim}"
        )
    return enc


def load_role_codec(
    settings: Settings,
    role: str,
    *,
    codec_id: str | None = None,
    models_dir: str | Path | None = None,
) -> LsaCodec | PrefixCodec:
    """The registered, hash-verified codec basis of ``role`` (default: settings.codec.codec)."""
    cid = codec_id or settings.codec.codec
    name = codec_artifact_name(settings, role, cid)
    store = _store(settings, models_dir)
    try:
        codec = load_codec(store.path(name))
    except (ArtifactError, CodecError) as exc:
        raise ModelArtifactError(
            f"codec for role {role}: {exc} (fit the bases with `ugvedge train codec`)"
        ) from exc
    if codec.codec_id != cid:
        raise ModelArtifactError(f"artifact {name!r} holds a {codec.codec_id!r} codec, not {cid!r}")
    if codec.latent_dim != settings.codec.latent_dim:
        raise ModelArtifactError(
            f"artifact {name!r} has latent_dim {codec.latent_dim}, settings say "
            f"{settings.codec.latent_dim}"
        )
    return codec
