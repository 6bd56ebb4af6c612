"""UplinkFrames: building, exact bit counting, and the edge-side checks with their status codes."""

from __future__ import annotations

import secrets

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.frames import (
    SESSION_TOKEN_CHARS,
    FrameError,
    build_uplink_frame,
    decode_frame_latent,
    frame_bits,
    frame_goal,
    paper_bits,
    role_from_proto,
    role_to_proto,
)
from ugvedge.v1 import common_pb2, edge_pb2

K_MIN, K_MAX = 1, 127


@pytest.fixture(scope="module")
def codec() -> LsaCodec:
    rng = np.random.default_rng(1)
    return LsaCodec.fit(rng.random((400, 128)).astype(np.float32))


def make(codec, *, role="front", k=20, dtype="float32", slot=5, x=None, episode_seed=200_003):
    x = np.linspace(0.1, 0.9, 128, dtype=np.float32) if x is None else x
    return build_uplink_frame(
        token=secrets.token_urlsafe(24),
        pair_id="pair-0001",
        role=role,
        slot=slot,
        latent_z=codec.encode(x, k),
        k=k,
        codec=codec,
        dtype=dtype,
        goal=(4.0, 0.5, -0.1) if role == "front" else None,
        scan_time_s=0.5,
        episode_seed=episode_seed,
    )


def _expect(code: str, fn) -> FrameError:
    with pytest.raises(FrameError) as info:
        fn()
    assert info.value.code == code
    assert grpc.StatusCode[info.value.code]  # the edge maps the name to a real status code
    return info.value


def test_token_length_constant() -> None:
    assert len(secrets.token_urlsafe(24)) == SESSION_TOKEN_CHARS


def test_goal_only_for_front(codec: LsaCodec) -> None:
    front, rear = make(codec, role="front"), make(codec, role="rear")
    assert front.HasField("goal") and not rear.HasField("goal")
    assert frame_goal(front) == pytest.approx((4.0, 0.5, -0.1))
    assert frame_goal(rear) is None
    z = codec.encode(np.zeros(128), 3)
    common = dict(
        token="t",
        pair_id="p",
        slot=1,
        latent_z=z,
        k=3,
        codec=codec,
        dtype="float32",
        scan_time_s=0.0,
        episode_seed=0,
    )
    with pytest.raises(ValueError, match="only the front"):
        build_uplink_frame(role="rear", goal=(1.0, 0.0, 0.0), **common)
    with pytest.raises(ValueError, match="must carry its goal"):
        build_uplink_frame(role="front", goal=None, **common)
    with pytest.raises(ValueError, match="finite"):
        build_uplink_frame(role="front", goal=(float("nan"), 0.0, 0.0), **common)
    with pytest.raises(ValueError, match="shape"):
        build_uplink_frame(role="rear", goal=None, **{**common, "k": 4})
    with pytest.raises(ValueError, match="k must be in"):
        build_uplink_frame(role="rear", goal=None, **{**common, "k": 0, "latent_z": z[:0]})
    with pytest.raises(ValueError, match="role"):
        build_uplink_frame(role="side", goal=None, **common)
    for bad in (-1, 2**64):
        with pytest.raises(ValueError, match="episode_seed"):
            build_uplink_frame(role="rear", goal=None, **{**common, "episode_seed": bad})
    no_goal = make(codec)
    no_goal.ClearField("goal")
    _expect("INVALID_ARGUMENT", lambda: frame_goal(no_goal))


@settings(max_examples=40, deadline=None)
@given(
    k=st.integers(1, 127),
    dtype=st.sampled_from(["float32", "float16"]),
    role=st.sampled_from(["front", "rear"]),
    gain=st.floats(-40, 40),
    slot=st.integers(0, 2**40),
    seed=st.integers(0, 2**64 - 1),
)
def test_frame_bits_is_serialized_size_without_stamp_and_episode_seed(
    codec, k, dtype, role, gain, slot, seed
) -> None:
    frame = make(codec, role=role, k=k, dtype=dtype, slot=slot, episode_seed=seed)
    assert frame.episode_seed == seed
    before = frame_bits(frame)
    unseeded = make(codec, role=role, k=k, dtype=dtype, slot=slot, episode_seed=0)
    assert before == frame_bits(unseeded) == len(unseeded.SerializeToString()) * 8
    seed_bytes = len(edge_pb2.UplinkFrame(episode_seed=seed).SerializeToString())  # tag + varint
    assert len(frame.SerializeToString()) * 8 == before + 8 * seed_bytes  # on the wire, not N_b
    frame.channel.gain_db = gain
    frame.channel.rate_bps = 1.2345e6
    frame.channel.bits_on_air = before
    frame.channel.t_up_s = 0.0123
    assert frame_bits(frame) == before  # stamping does not change the count
    cleared = edge_pb2.UplinkFrame()
    cleared.CopyFrom(frame)
    cleared.ClearField("channel")
    cleared.ClearField("episode_seed")
    assert frame_bits(frame) == len(cleared.SerializeToString()) * 8
    assert frame_bits(frame) > paper_bits(k, dtype)
    frame.channel.Clear()  # present but empty stamp: still the same count
    assert frame_bits(frame) == before


def test_paper_bits() -> None:
    assert paper_bits(127, "float32") == 4064 and paper_bits(19, "float16") == 304
    with pytest.raises(ValueError):
        paper_bits(3, "int8")


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_decode_good_frame(codec: LsaCodec, dtype: str) -> None:
    x = np.linspace(0.1, 0.9, 128, dtype=np.float32)
    frame = make(codec, k=30, dtype=dtype, x=x)
    out = decode_frame_latent(frame, codec, K_MIN, K_MAX)
    expected = codec.decode(codec.encode(x, 30), 30)
    assert out.shape == (128,) and out.dtype == np.float32
    np.testing.assert_allclose(out, expected, atol=0 if dtype == "float32" else 2e-3)


def test_codec_mismatch_is_failed_precondition(codec: LsaCodec) -> None:
    frame = make(codec)
    rng = np.random.default_rng(2)
    other = LsaCodec.fit(rng.random((400, 128)))
    err = _expect("FAILED_PRECONDITION", lambda: decode_frame_latent(frame, other, K_MIN, K_MAX))
    assert codec.version in err.message and other.version in err.message
    prefix = PrefixCodec(codec.mean, np.ones(128))
    _expect("FAILED_PRECONDITION", lambda: decode_frame_latent(frame, prefix, K_MIN, K_MAX))


def test_bad_frames_are_invalid_argument(codec: LsaCodec) -> None:
    def decode(f):
        return lambda: decode_frame_latent(f, codec, K_MIN, K_MAX)

    for k in (0, 128, 1000):
        f = make(codec, k=20)
        f.k = k
        assert "k must be in 1..127" in _expect("INVALID_ARGUMENT", decode(f)).message
    f = make(codec, k=20)
    f.payload = f.payload[:-4]
    assert "76 bytes but k=20" in _expect("INVALID_ARGUMENT", decode(f)).message
    f = make(codec, k=20, dtype="float16")
    f.dtype = edge_pb2.DTYPE_FLOAT32  # payload now half the size the dtype needs
    _expect("INVALID_ARGUMENT", decode(f))
    f = make(codec, k=20)
    f.dtype = edge_pb2.DTYPE_UNSPECIFIED
    assert "dtype" in _expect("INVALID_ARGUMENT", decode(f)).message
    f = make(codec, k=2)
    f.payload = np.array([0.5, np.nan], dtype="<f4").tobytes()
    assert "not finite" in _expect("INVALID_ARGUMENT", decode(f)).message


def test_role_mapping() -> None:
    assert role_to_proto("front") == common_pb2.ROLE_FRONT
    assert role_to_proto("rear") == common_pb2.ROLE_REAR
    for role in ("front", "rear"):
        assert role_from_proto(role_to_proto(role)) == role
    _expect("INVALID_ARGUMENT", lambda: role_from_proto(common_pb2.ROLE_UNSPECIFIED))
    with pytest.raises(ValueError):
        role_to_proto("left")
