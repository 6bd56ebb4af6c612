"""Packing the k latent coefficients of a frame into bytes: little-endian float32 or float16."""

from __future__ import annotations

from typing import Literal

import numpy as np

from ugvedge.codec import CodecError

PayloadDtype = Literal["float32", "float16"]
_WIRE: dict[str, np.dtype] = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2")}
BITS_PER_VALUE: dict[str, int] = {name: dt.itemsize * 8 for name, dt in _WIRE.items()}


def wire_dtype(dtype: str) -> np.dtype:
    """The little-endian numpy dtype of a payload dtype name; CodecError if unknown."""
    try:
        return _WIRE[dtype]
    except (KeyError, TypeError):
        raise CodecError(f"payload dtype must be one of {sorted(_WIRE)}, got {dtype!r}") from None


def pack_payload(values: np.ndarray, dtype: str) -> bytes:
    """k values -> bytes. Non-finite values (including float16 overflow past 65504) are refused:
    the receiver would refuse them anyway, so fail where the bug is."""
    wire = wire_dtype(dtype)
    a = np.asarray(values)
    if a.ndim != 1:
        raise CodecError(f"payload values must be 1-D, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise CodecError(f"payload values must be numeric, got dtype {a.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        packed = a.astype(wire)
    if not np.isfinite(packed).all():
        bad = int(np.flatnonzero(~np.isfinite(packed))[0])
        raise CodecError(
            f"payload value {a[bad]!r} at index {bad} is not finite as {dtype}"
            + (" (float16 overflows past 65504)" if dtype == "float16" else "")
        )
    return packed.tobytes()


def unpack_payload(payload: bytes, k: int, dtype: str) -> np.ndarray:
    """bytes -> (k,) float32; CodecError if the length disagrees with k and dtype or a value is
    NaN or infinite."""
    wire = wire_dtype(dtype)
    expected = int(k) * wire.itemsize
    if k < 0 or len(payload) != expected:
        raise CodecError(
            f"payload is {len(payload)} bytes but k={k} values of {dtype} need {expected} bytes"
        )
    values = np.frombuffer(payload, dtype=wire).astype(np.float32)
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise CodecError(f"payload value at index {bad} is {values[bad]} (not finite)")
    return values
