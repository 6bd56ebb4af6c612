"""LSA and prefix codecs: exact full-rank round trip, error vs k, explained variance, files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ugvedge.codec import CodecError, LsaCodec, PrefixCodec, fit_codec, load_codec
from ugvedge.payload import pack_payload, unpack_payload

D = 128


def lowrank_corpus(rows: int = 2000, rank: int = 12, seed: int = 0) -> np.ndarray:
    """Latent-like corpus in [0, 1]^128 with correlated coordinates (so LSA has work to do)."""
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(rows, rank)) @ rng.normal(size=(rank, D)) / np.sqrt(rank)
    return (1 / (1 + np.exp(-(mix + 0.05 * rng.normal(size=(rows, D)))))).astype(np.float32)


@pytest.fixture(scope="module")
def corpus() -> np.ndarray:
    return lowrank_corpus()


@pytest.fixture(scope="module")
def lsa(corpus: np.ndarray) -> LsaCodec:
    return LsaCodec.fit(corpus)


@pytest.fixture(scope="module")
def prefix(corpus: np.ndarray) -> PrefixCodec:
    return PrefixCodec.fit(corpus)


def test_basis_is_orthonormal(lsa: LsaCodec) -> None:
    v = lsa.basis.astype(np.float64)
    assert np.allclose(v.T @ v, np.eye(D), atol=1e-5)
    assert lsa.latent_dim == D and len(lsa.version) == 16


@pytest.mark.parametrize("codec_name", ["lsa", "prefix"])
def test_full_k_roundtrip_is_exact(codec_name: str, corpus: np.ndarray) -> None:
    codec = fit_codec(codec_name, corpus)
    x = corpus[:256]
    z = codec.encode(x, D)
    assert z.dtype == np.float32 and z.shape == (256, D)
    np.testing.assert_allclose(codec.decode(z, D), x, atol=2e-6)


def test_small_corpus_still_gives_full_basis() -> None:
    small = lowrank_corpus(rows=20)  # N < 128: basis completed to 128 x 128
    codec = LsaCodec.fit(small)
    v = codec.basis.astype(np.float64)
    assert np.allclose(v.T @ v, np.eye(D), atol=1e-5)
    x = lowrank_corpus(rows=5, seed=9)
    np.testing.assert_allclose(codec.decode(codec.encode(x, D), D), x, atol=2e-6)


def _mse_by_k(codec: LsaCodec | PrefixCodec, x: np.ndarray) -> np.ndarray:
    return np.array(
        [np.mean((codec.decode(codec.encode(x, k), k) - x) ** 2) for k in range(1, D + 1)]
    )


@pytest.mark.parametrize("codec_name", ["lsa", "prefix"])
def test_error_non_increasing_in_k(codec_name: str, corpus: np.ndarray) -> None:
    codec = fit_codec(codec_name, corpus)
    mse = _mse_by_k(codec, corpus)
    assert np.all(np.diff(mse) <= 1e-9), np.diff(mse).max()
    assert mse[-1] < 1e-11
    if codec_name == "lsa":  # rank-12 corpus: 16 directions keep nearly everything
        assert mse[0] > 10 * mse[15]


def test_explained_variance_monotone_and_matches_error(lsa: LsaCodec, corpus: np.ndarray) -> None:
    evr = lsa.explained_variance_ratio()
    assert evr.shape == (D,) and np.all(np.diff(evr) >= 0)
    assert 0 < evr[0] <= evr[-1] and evr[-1] == pytest.approx(1.0)
    # On the fitting corpus, 1 - EVR(k) is exactly the relative residual energy.
    total = np.sum((corpus - corpus.mean(0)) ** 2)
    for k in (1, 5, 12, 40):
        resid = np.sum((lsa.decode(lsa.encode(corpus, k), k) - corpus) ** 2)
        assert resid / total == pytest.approx(1 - evr[k - 1], abs=1e-4)


def test_lsa_beats_prefix_on_held_out_latents(corpus: np.ndarray) -> None:
    train, held_out = corpus[:1500], corpus[1500:]
    lsa, prefix = LsaCodec.fit(train), PrefixCodec.fit(train)
    for k in (1, 4, 12, 25):  # rank-12 corpus: from k = 12 LSA keeps almost everything
        e_lsa = np.mean((lsa.decode(lsa.encode(held_out, k), k) - held_out) ** 2)
        e_pre = np.mean((prefix.decode(prefix.encode(held_out, k), k) - held_out) ** 2)
        assert e_lsa < (0.9 if k < 12 else 0.05) * e_pre
    p_evr = prefix.explained_variance_ratio()
    assert np.all(np.diff(p_evr) >= 0) and p_evr[-1] == pytest.approx(1.0)


def test_prefix_fills_the_rest_with_the_mean(prefix: PrefixCodec, corpus: np.ndarray) -> None:
    x = corpus[3]
    out = prefix.decode(prefix.encode(x, 10), 10)
    np.testing.assert_array_equal(out[:10], x[:10])
    np.testing.assert_allclose(out[10:], corpus.astype(np.float64).mean(0)[10:], atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(x=arrays(np.float32, D, elements=st.floats(0, 1, width=32)), k=st.integers(1, 127))
def test_float16_payload_error_bound(lsa: LsaCodec, x: np.ndarray, k: int) -> None:
    """float16 rounds each value with relative error <= 2^-11 (plus 2^-25 near zero); V's rows
    have norm <= 1, so the decoded error per entry is bounded by that error's L2 norm."""
    z = lsa.encode(x, k)
    z16 = unpack_payload(pack_payload(z, "float16"), k, "float16")
    err_z = np.abs(z16 - z)
    assert np.all(err_z <= np.abs(z) * 2.0**-11 + 2.0**-24)
    bound = np.linalg.norm(np.abs(z) * 2.0**-11 + 2.0**-24) + 1e-6
    assert np.abs(lsa.decode(z16, k) - lsa.decode(z, k)).max() <= bound


def test_save_load_roundtrip_and_version(
    tmp_path: Path, lsa: LsaCodec, prefix: PrefixCodec
) -> None:
    for codec, cls in ((lsa, LsaCodec), (prefix, PrefixCodec)):
        path = codec.save(tmp_path / f"{codec.codec_id}_front.npz")
        assert path.name == f"{codec.codec_id}_front.npz"
        loaded = load_codec(path)
        assert isinstance(loaded, cls) and loaded.version == codec.version
        x = np.linspace(0, 1, D, dtype=np.float32)
        np.testing.assert_array_equal(loaded.encode(x, 17), codec.encode(x, 17))
    assert lsa.version != prefix.version
    assert LsaCodec.fit(lowrank_corpus()).version == lsa.version  # deterministic fit
    assert LsaCodec.fit(lowrank_corpus(seed=1)).version != lsa.version


def test_tampered_or_wrong_file_refused(tmp_path: Path, lsa: LsaCodec) -> None:
    path = lsa.save(tmp_path / "lsa.npz")
    data = dict(np.load(path))
    data["mean"] = data["mean"] + np.float32(1e-3)
    np.savez(tmp_path / "tampered.npz", **data)
    with pytest.raises(CodecError, match="does not match its contents"):
        load_codec(tmp_path / "tampered.npz")
    with pytest.raises(CodecError, match="expected 'prefix'"):
        PrefixCodec.load(path)
    with pytest.raises(CodecError, match="not found"):
        load_codec(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(CodecError, match="not a ugvedge codec"):
        load_codec(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(CodecError, match="cannot read"):
        load_codec(tmp_path / "junk.npz")


@pytest.mark.parametrize("k", [0, -1, 129, 1.5, True, "3"])
def test_bad_k_refused(lsa: LsaCodec, k: object) -> None:
    x = np.zeros(D, dtype=np.float32)
    with pytest.raises(CodecError, match="k must be"):
        lsa.encode(x, k)  # type: ignore[arg-type]
    with pytest.raises(CodecError, match="k must be"):
        lsa.decode(np.zeros(3, dtype=np.float32), k)  # type: ignore[arg-type]


def test_bad_shapes_and_corpora_refused(lsa: LsaCodec) -> None:
    with pytest.raises(CodecError, match="x must have shape"):
        lsa.encode(np.zeros(127), 5)
    with pytest.raises(CodecError, match="z must have shape"):
        lsa.decode(np.zeros(6), 5)
    with pytest.raises(CodecError, match="2-D"):
        LsaCodec.fit(np.zeros(D))
    with pytest.raises(CodecError, match="NaN"):
        LsaCodec.fit(np.full((10, D), np.nan))
    with pytest.raises(CodecError, match="unknown codec"):
        fit_codec("zip", np.zeros((10, D)))
