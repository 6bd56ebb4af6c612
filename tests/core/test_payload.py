"""Payload packing: little-endian float32/float16, length and finiteness checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ugvedge.codec import CodecError
from ugvedge.payload import pack_payload, unpack_payload


def test_little_endian_layout() -> None:
    assert pack_payload(np.array([1.0]), "float32") == b"\x00\x00\x80\x3f"
    assert pack_payload(np.array([1.0]), "float16") == b"\x00\x3c"
    assert len(pack_payload(np.zeros(127), "float32")) == 508


@given(arrays(np.float32, st.integers(1, 127), elements=st.floats(-1e4, 1e4, width=32)))
def test_float32_roundtrip_exact(values: np.ndarray) -> None:
    out = unpack_payload(pack_payload(values, "float32"), len(values), "float32")
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, values)


def test_length_mismatch_refused() -> None:
    payload = pack_payload(np.zeros(10), "float32")
    with pytest.raises(CodecError, match="40 bytes but k=11 values of float32 need 44"):
        unpack_payload(payload, 11, "float32")
    with pytest.raises(CodecError, match="need 20 bytes"):
        unpack_payload(payload, 10, "float16")


def test_non_finite_refused() -> None:
    bad = np.array([0.0, np.nan], dtype="<f4").tobytes()
    with pytest.raises(CodecError, match="index 1"):
        unpack_payload(bad, 2, "float32")
    with pytest.raises(CodecError, match="not finite"):
        unpack_payload(np.array([np.inf], dtype="<f2").tobytes(), 1, "float16")
    with pytest.raises(CodecError, match="not finite"):
        pack_payload(np.array([1.0, np.inf]), "float32")
    with pytest.raises(CodecError, match="float16 overflows"):
        pack_payload(np.array([1e6]), "float16")


def test_bad_dtype_and_shape_refused() -> None:
    with pytest.raises(CodecError, match="dtype must be one of"):
        pack_payload(np.zeros(3), "float64")
    with pytest.raises(CodecError, match="dtype must be one of"):
        unpack_payload(b"", 0, "int8")
    with pytest.raises(CodecError, match="1-D"):
        pack_payload(np.zeros((2, 2)), "float32")
