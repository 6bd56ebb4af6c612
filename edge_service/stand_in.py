"""Stand-in models for tests and the load benchmark, never for serving a real run.

Untrained (random-init) PPO policies of the served shapes and codec bases fitted on synthetic
latents, registered in a *temporary* models directory with ``"trained": false`` /
``"synthetic": true`` in their manifest meta. Inference and decode cost the same as the real
artifacts of the same architecture; the commands mean nothing. Refuses to write into a directory
whose manifest already holds real artifacts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edge_service.policies import register_untrained_policies
from ugvedge.artifacts import ArtifactStore, codec_artifact_name
from ugvedge.codec import fit_codec
from ugvedge.config import ROLES, Settings


def synthetic_corpus(n: int, dim: int, seed: int) -> np.ndarray:
    """Latent-like vectors in [0, 1]^dim with a decaying spectrum (so LSA has structure)."""
    rng = np.random.default_rng(seed)
    scales = 1.0 / np.sqrt(1.0 + np.arange(dim))
    mix = rng.normal(size=(dim, dim)) * scales[:, None]
    x = 0.5 + 0.15 * rng.normal(size=(n, dim)) @ mix / np.sqrt(dim) * 4
    return np.clip(x, 0.0, 1.0).astype(np.float32)


def build_stand_in_models(
    models_dir: str | Path,
    settings: Settings,
    *,
    seed: int = 0,
    net_arch: list[int] | None = None,
) -> ArtifactStore:
    """Register stand-in codecs (per role) and untrained pi1..pi3 under ``models_dir``."""
    store = ArtifactStore(models_dir)
    for i, role in enumerate(ROLES):
        name = codec_artifact_name(settings, role)
        if store.has(name) and not store.meta(name).get("synthetic"):
            raise RuntimeError(f"{models_dir} already holds a real codec {name!r}; use a temp dir")
        codec = fit_codec(
            settings.codec.codec, synthetic_corpus(512, settings.codec.latent_dim, seed + i)
        )
        path = codec.save(Path(models_dir) / f"{name}_synthetic.npz")
        store.register(
            name,
            path,
            f"codec_{codec.codec_id}",
            {"synthetic": True, "purpose": "tests/benchmarks", "seed": seed + i},
        )
    register_untrained_policies(store, seed=seed, net_arch=net_arch)
    return store
