"""Codec fitting: the all-k MSE curve equals real encode/decode; the pipeline on a tiny corpus
saves, registers and plots both codecs per role and writes the latent traces."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.codec_fit import fit_codecs, reconstruction_mse_curve
from training.encoder_pretrain import pretrain_encoders
from ugv_client.artifacts_loader import load_role_codec
from ugvedge.artifacts import ArtifactStore
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import Settings


def test_mse_curve_matches_encode_decode() -> None:
    rng = np.random.default_rng(0)
    # correlated latents in [0, 1]: a few factors mixed into 128 sigmoid outputs
    factors = rng.standard_normal((300, 6))
    x = 1 / (1 + np.exp(-(factors @ rng.standard_normal((6, 128)) * 0.5)))
    held = x[200:].astype(np.float32)
    for cls in (LsaCodec, PrefixCodec):
        codec = cls.fit(x[:200])
        curve = reconstruction_mse_curve(codec, held)
        assert curve.shape == (128,) and curve[-1] == pytest.approx(0.0, abs=1e-12)
        for k in (1, 6, 19, 64, 127):
            rec = codec.decode(codec.encode(held, k), k)
            assert curve[k - 1] == pytest.approx(np.mean((held - rec) ** 2), rel=1e-3, abs=1e-9)
    lsa = reconstruction_mse_curve(LsaCodec.fit(x[:200]), held)
    pre = reconstruction_mse_curve(PrefixCodec.fit(x[:200]), held)
    assert lsa[5] < 0.1 * pre[5]  # 6 factors: LSA captures them with 6 components, prefix can't


@pytest.mark.slow
def test_fit_codecs_on_a_tiny_corpus(tiny_settings: Settings, tmp_path: Path) -> None:
    models = tmp_path / "models"
    pretrain_encoders(
        tiny_settings,
        run_dir=tmp_path / "enc",
        models_dir=models,
        train_episodes=1,
        val_episodes=1,
        epochs=1,
        seed=0,
        resume=False,
        command="test",
        max_steps=1,
        show_progress=False,
    )
    summary = fit_codecs(
        tiny_settings,
        run_dir=tmp_path / "codec",
        models_dir=models,
        docs_dir=tmp_path / "docs",
        command="test",
        show_progress=False,
    )
    store = ArtifactStore(models)
    assert store.verify_all() == {}
    for role in ("front", "rear"):
        for cid in ("lsa", "prefix"):
            name = f"codec_{cid}_{role}"
            meta = store.meta(name)
            assert meta["corpus"]["encoder_sha256"] == store.entry(f"encoder_{role}")["sha256"]
            ev = meta["explained_variance_at_k"]
            assert ev["1"] <= ev["19"] <= ev["127"] <= 1.0 + 1e-9
            codec = load_role_codec(tiny_settings, role, codec_id=cid, models_dir=models)
            assert codec.version == meta["version"]
    with np.load(models / "latent_traces.npz") as z:
        t = summary["traces"]["slots"]
        assert z["front"].shape == (t, 128) and z["rear"].shape == (t, 128)
        assert z["goal"].shape == (t, 3) and (np.diff(z["slot"]) == 1).all()
    assert (models / "latent_traces.npz").stat().st_size < 5 * 1024 * 1024
    assert (tmp_path / "docs" / "codec_explained_variance.png").stat().st_size > 1000
    assert (tmp_path / "docs" / "codec_reconstruction_mse.png").stat().st_size > 1000
