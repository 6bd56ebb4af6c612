"""Loading what the edge serves from versioned artifacts: one codec basis per role, pi1..pi3."""

from __future__ import annotations

from edge_service.policies import PolicySet
from ugvedge.artifacts import ArtifactError, ArtifactStore, codec_artifact_name
from ugvedge.codec import CodecError, LsaCodec, PrefixCodec, load_codec
from ugvedge.config import ROLES, Settings


class ModelLoadError(RuntimeError):
    """An artifact the edge needs is missing, tampered or of the wrong kind."""


def load_codecs(settings: Settings, store: ArtifactStore) -> dict[str, LsaCodec | PrefixCodec]:
    """The codec basis of each role (the UGVs must hold the same; Join tells them the version)."""
    codecs: dict[str, LsaCodec | PrefixCodec] = {}
    for role in ROLES:
        name = codec_artifact_name(settings, role)
        try:
            codec = load_codec(store.path(name))
        except (ArtifactError, CodecError) as exc:
            raise ModelLoadError(
                f"codec for role {role}: {exc}. Fit the bases (`ugvedge train codec`) or set "
                "--models-dir."
            ) from exc
        if codec.codec_id != settings.codec.codec:
            raise ModelLoadError(
                f"artifact {name!r} holds a {codec.codec_id!r} codec, settings "
                f"say codec.codec={settings.codec.codec!r}"
            )
        if codec.latent_dim != settings.codec.latent_dim:
            raise ModelLoadError(
                f"artifact {name!r} has latent_dim {codec.latent_dim}, settings "
                f"say {settings.codec.latent_dim}"
            )
        codecs[role] = codec
    return codecs


def load_models(settings: Settings) -> tuple[dict[str, LsaCodec | PrefixCodec], PolicySet]:
    store = ArtifactStore(settings.paths.models_dir)
    codecs = load_codecs(settings, store)
    try:
        policies = PolicySet.from_artifacts(store, settings.edge.policy_artifacts)
    except RuntimeError as exc:
        raise ModelLoadError(str(exc)) from exc
    return codecs, policies
