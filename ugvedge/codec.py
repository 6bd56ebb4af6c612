"""Stage-2 compression of a latent x in [0,1]^128 to k values (DESIGN.md section 5).

``LsaCodec`` is LSA done properly: a basis theta_d = (mean, V) fitted by SVD over a corpus of
latents, z = (x - mean) V[:, :k], x~ = mean + z V[:, :k]^T. ``PrefixCodec`` is the paper's literal
reading (the SVD of one 1 x n vector is rank 1): z = x[:k], the rest filled with the corpus mean.
Both ends of a link must hold the same basis, so each codec's ``version`` is a content hash of it
and frames carry it; ``load`` refuses a file whose contents do not match its stored version.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import ClassVar

import numpy as np

_F32 = np.float32


class CodecError(ValueError):
    """Bad k, bad payload, bad corpus, tampered file or codec version mismatch."""


def _content_version(codec_id: str, *arrays: np.ndarray) -> str:
    """16 hex chars of SHA-256 over the codec id and the exact bytes, dtypes and shapes."""
    h = hashlib.sha256(codec_id.encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _check_corpus(corpus: np.ndarray) -> np.ndarray:
    c = np.asarray(corpus, dtype=np.float64)
    if c.ndim != 2:
        raise CodecError(f"corpus must be a 2-D (N, latent_dim) array, got shape {c.shape}")
    if c.shape[0] < 2 or c.shape[1] < 1:
        raise CodecError(f"corpus needs at least 2 rows and 1 column, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise CodecError("corpus contains NaN or infinite values")
    return c


class _CodecBase:
    """Input checks shared by both codecs."""

    codec_id: ClassVar[str]
    mean: np.ndarray

    @property
    def latent_dim(self) -> int:
        return int(self.mean.shape[0])

    def _check_k(self, k: int) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise CodecError(f"k must be an integer, got {k!r}")
        if not 1 <= int(k) <= self.latent_dim:
            raise CodecError(f"k must be in 1..{self.latent_dim}, got {k}")
        return int(k)

    def _check_x(self, x: np.ndarray) -> np.ndarray:
        a = np.asarray(x, dtype=_F32)
        if a.ndim not in (1, 2) or a.shape[-1] != self.latent_dim:
            raise CodecError(
                f"x must have shape ({self.latent_dim},) or (B, {self.latent_dim}), got {a.shape}"
            )
        return a

    def _check_z(self, z: np.ndarray, k: int) -> np.ndarray:
        a = np.asarray(z, dtype=_F32)
        if a.ndim not in (1, 2) or a.shape[-1] != k:
            raise CodecError(f"z must have shape ({k},) or (B, {k}) for k={k}, got {a.shape}")
        return a

    def describe(self) -> dict[str, object]:
        return {"codec_id": self.codec_id, "version": self.version, "latent_dim": self.latent_dim}

    @property
    def version(self) -> str:  # pragma: no cover - overridden
        raise NotImplementedError


class LsaCodec(_CodecBase):
    """Latent-space SVD basis (mean, V): keeps the k directions of largest corpus variance."""

    codec_id: ClassVar[str] = "lsa"

    def __init__(self, mean: np.ndarray, basis: np.ndarray, singular_values: np.ndarray) -> None:
        self.mean = np.ascontiguousarray(mean, dtype=_F32)
        self.basis = np.ascontiguousarray(basis, dtype=_F32)  # V: (d, d), columns = directions
        self.singular_values = np.ascontiguousarray(singular_values, dtype=np.float64)
        d = self.mean.shape[0]
        if self.mean.ndim != 1 or self.basis.shape != (d, d) or self.singular_values.shape != (d,):
            raise CodecError(
                f"inconsistent LSA basis: mean {self.mean.shape}, V {self.basis.shape}, "
                f"singular values {self.singular_values.shape}"
            )
        self._version = _content_version(self.codec_id, self.mean, self.basis)

    @property
    def version(self) -> str:
        return self._version

    @classmethod
    def fit(cls, corpus: np.ndarray) -> LsaCodec:
        """Fit (mean, V) by SVD of the centred (N, d) corpus; V is completed to a full d x d
        orthonormal basis when N < d so that k = d round-trips exactly."""
        c = _check_corpus(corpus)
        n, d = c.shape
        mean = c.mean(axis=0)
        centred = c - mean
        # For tall corpora, SVD of the d x d R factor gives the same singular values and right
        # singular vectors as the corpus itself, without an N x d U matrix.
        m = np.linalg.qr(centred, mode="r") if n > 2 * d else centred
        _, s, vt = np.linalg.svd(m, full_matrices=False)
        v = vt.T
        if v.shape[1] < d:  # complete the basis with an orthonormal complement
            q, _ = np.linalg.qr(np.hstack([v, np.eye(d)]))
            v = np.hstack([v, q[:, v.shape[1] : d]])
            s = np.concatenate([s, np.zeros(d - s.shape[0])])
        # Deterministic signs: each direction's largest-magnitude entry is positive.
        idx = np.argmax(np.abs(v), axis=0)
        signs = np.sign(v[idx, np.arange(d)])
        signs[signs == 0] = 1.0
        return cls(mean, v * signs, s)

    def encode(self, x: np.ndarray, k: int) -> np.ndarray:
        """(d,) or (B, d) latents -> (k,) or (B, k) coefficients, float32."""
        k = self._check_k(k)
        a = self._check_x(x)
        return np.asarray((a - self.mean) @ self.basis[:, :k], dtype=_F32)

    def decode(self, z: np.ndarray, k: int) -> np.ndarray:
        """(k,) or (B, k) coefficients -> (d,) or (B, d) reconstructed latents, float32."""
        k = self._check_k(k)
        return self.decode_checked(self._check_z(z, k), k)

    def decode_checked(self, z: np.ndarray, k: int) -> np.ndarray:
        """``decode`` of a (k,) or (B, k) float32 ``z`` already checked against k (the edge's
        frame path, which checked k and the payload itself): the same arithmetic, no checks."""
        return np.asarray(self.mean + z @ self.basis[:, :k].T, dtype=_F32)

    def explained_variance_ratio(self) -> np.ndarray:
        """Cumulative fraction of corpus variance kept by the first k directions, k = 1..d."""
        var = self.singular_values**2
        total = var.sum()
        if total <= 0.0:
            return np.ones(self.latent_dim)
        return np.minimum(np.cumsum(var) / total, 1.0)

    def save(self, path: str | Path) -> Path:
        return _save_npz(
            path,
            codec_id=np.array(self.codec_id),
            version=np.array(self.version),
            mean=self.mean,
            basis=self.basis,
            singular_values=self.singular_values,
        )

    @classmethod
    def load(cls, path: str | Path) -> LsaCodec:
        data = _load_npz(path, cls.codec_id, ("mean", "basis", "singular_values"))
        codec = cls(data["mean"], data["basis"], data["singular_values"])
        _check_version(codec, data, path)
        return codec


class PrefixCodec(_CodecBase):
    """The paper's literal reading: send x[:k]; the receiver fills x[k:] with the corpus mean."""

    codec_id: ClassVar[str] = "prefix"

    def __init__(self, mean: np.ndarray, variance: np.ndarray) -> None:
        self.mean = np.ascontiguousarray(mean, dtype=_F32)
        self.variance = np.ascontiguousarray(variance, dtype=np.float64)
        if self.mean.ndim != 1 or self.variance.shape != self.mean.shape:
            raise CodecError(
                f"inconsistent prefix codec: mean {self.mean.shape}, variance {self.variance.shape}"
            )
        self._version = _content_version(self.codec_id, self.mean)

    @property
    def version(self) -> str:
        return self._version

    @classmethod
    def fit(cls, corpus: np.ndarray) -> PrefixCodec:
        c = _check_corpus(corpus)
        return cls(c.mean(axis=0), c.var(axis=0))

    def encode(self, x: np.ndarray, k: int) -> np.ndarray:
        k = self._check_k(k)
        a = self._check_x(x)
        return np.array(a[..., :k], dtype=_F32)

    def decode(self, z: np.ndarray, k: int) -> np.ndarray:
        k = self._check_k(k)
        return self.decode_checked(self._check_z(z, k), k)

    def decode_checked(self, z: np.ndarray, k: int) -> np.ndarray:
        """``decode`` without the checks (see ``LsaCodec.decode_checked``)."""
        out = np.broadcast_to(self.mean, (*z.shape[:-1], self.latent_dim)).copy()
        out[..., :k] = z
        return out

    def explained_variance_ratio(self) -> np.ndarray:
        """Cumulative fraction of corpus variance in the first k coordinates (the error of the
        mean fill is exactly the variance of the coordinates not sent)."""
        total = self.variance.sum()
        if total <= 0.0:
            return np.ones(self.latent_dim)
        return np.minimum(np.cumsum(self.variance) / total, 1.0)

    def save(self, path: str | Path) -> Path:
        return _save_npz(
            path,
            codec_id=np.array(self.codec_id),
            version=np.array(self.version),
            mean=self.mean,
            variance=self.variance,
        )

    @classmethod
    def load(cls, path: str | Path) -> PrefixCodec:
        data = _load_npz(path, cls.codec_id, ("mean", "variance"))
        codec = cls(data["mean"], data["variance"])
        _check_version(codec, data, path)
        return codec


Codec = LsaCodec | PrefixCodec
_CODECS: dict[str, type[LsaCodec] | type[PrefixCodec]] = {
    LsaCodec.codec_id: LsaCodec,
    PrefixCodec.codec_id: PrefixCodec,
}


def load_codec(path: str | Path) -> LsaCodec | PrefixCodec:
    """Load a saved codec of either kind, dispatching on the codec id stored in the file."""
    with _open_npz(path) as data:
        if "codec_id" not in data:
            raise CodecError(f"{path}: not a ugvedge codec file (no codec_id)")
        codec_id = str(data["codec_id"])
    if codec_id not in _CODECS:
        raise CodecError(f"{path}: unknown codec id {codec_id!r}; known: {sorted(_CODECS)}")
    return _CODECS[codec_id].load(path)


def fit_codec(codec_id: str, corpus: np.ndarray) -> LsaCodec | PrefixCodec:
    """Fit the codec named by ``codec_id`` ("lsa" or "prefix", settings.codec.codec)."""
    if codec_id not in _CODECS:
        raise CodecError(f"unknown codec id {codec_id!r}; known: {sorted(_CODECS)}")
    return _CODECS[codec_id].fit(corpus)


# -- file helpers --------------------------------------------------------------------------------
def _save_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    """Write exactly ``path`` (numpy would append .npz) atomically, so readers never see half."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def _open_npz(path: str | Path) -> np.lib.npyio.NpzFile:
    p = Path(path)
    if not p.is_file():
        raise CodecError(f"codec file not found: {p}")
    try:
        return np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CodecError(f"{p}: cannot read codec file: {exc}") from exc


def _load_npz(path: str | Path, codec_id: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    with _open_npz(path) as data:
        if "codec_id" not in data:
            raise CodecError(f"{path}: not a ugvedge codec file (no codec_id)")
        stored_id = str(data["codec_id"])
        if stored_id != codec_id:
            raise CodecError(f"{path}: holds a {stored_id!r} codec, expected {codec_id!r}")
        missing = [k for k in ("version", *keys) if k not in data]
        if missing:
            raise CodecError(f"{path}: codec file lacks {missing}")
        return {k: np.array(data[k]) for k in ("version", *keys)}


def _check_version(codec: _CodecBase, data: dict[str, np.ndarray], path: str | Path) -> None:
    stored = str(data["version"])
    if stored != codec.version:
        raise CodecError(
            f"{path}: stored version {stored} does not match its contents ({codec.version}); "
            "the file was modified or corrupted"
        )
