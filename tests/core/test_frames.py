"""UplinkFrames and stream bindings: building, exact bit counting, and the edge-side checks with
their status codes."""

from __future__ import annotations

import secrets

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.frames import (
    MD_CODEC_VERSION,
    MD_DTYPE,
    MD_PAIR,
    MD_ROLE,
    MD_TOKEN,
    SESSION_TOKEN_CHARS,
    FrameError,
    StreamBinding,
    build_uplink_frame,
    decode_frame_latent,
    frame_bits,
    frame_bits_for_k,
    frame_goal,
    frame_position,
    overhead_bits,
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


def make(
    codec, *, role="front", k=20, dtype="float32", slot=5, x=None, episode_seed=200_003, pos=None
):
    x = np.linspace(0.1, 0.9, 128, dtype=np.float32) if x is None else x
    return build_uplink_frame(
        role=role,
        slot=slot,
        latent_z=codec.encode(x, k),
        dtype=dtype,
        goal=(4.0, 0.5, -0.1) if role == "front" else None,
        episode_seed=episode_seed,
        position_xy=pos,
    )


def binding(codec, **kw) -> StreamBinding:
    fields = dict(
        token=secrets.token_urlsafe(24),
        pair_id="pair-0001",
        role="front",
        codec_id=codec.codec_id,
        codec_version=codec.version,
        dtype="float32",
    )
    return StreamBinding(**{**fields, **kw})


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
    assert len(front.goal) == 3 and len(rear.goal) == 0
    assert frame_goal(front, "front") == pytest.approx((4.0, 0.5, -0.1))
    assert frame_goal(rear, "rear") is None
    z = codec.encode(np.zeros(128), 3)
    common = dict(slot=1, latent_z=z, dtype="float32", episode_seed=0)
    with pytest.raises(ValueError, match="only the front"):
        build_uplink_frame(role="rear", goal=(1.0, 0.0, 0.0), **common)
    with pytest.raises(ValueError, match="must carry its goal"):
        build_uplink_frame(role="front", goal=None, **common)
    with pytest.raises(ValueError, match="finite"):
        build_uplink_frame(role="front", goal=(float("nan"), 0.0, 0.0), **common)
    with pytest.raises(ValueError, match="3 finite floats"):
        build_uplink_frame(role="front", goal=(1.0, 2.0), **common)
    with pytest.raises(ValueError, match="non-empty 1-D"):
        build_uplink_frame(role="rear", goal=None, **{**common, "latent_z": z[:0]})
    with pytest.raises(ValueError, match="role"):
        build_uplink_frame(role="side", goal=None, **common)
    with pytest.raises(ValueError, match="position_xy"):
        build_uplink_frame(role="rear", goal=None, position_xy=(np.inf, 0.0), **common)
    for bad in (-1, 2**64):
        with pytest.raises(ValueError, match="episode_seed"):
            build_uplink_frame(role="rear", goal=None, **{**common, "episode_seed": bad})
    no_goal = make(codec)
    del no_goal.goal[:]
    assert (
        "goal vector" in _expect("INVALID_ARGUMENT", lambda: frame_goal(no_goal, "front")).message
    )
    short = make(codec)
    del short.goal[2]
    _expect("INVALID_ARGUMENT", lambda: frame_goal(short, "front"))
    nan_goal = make(codec)
    nan_goal.goal[1] = float("nan")
    assert "finite" in _expect("INVALID_ARGUMENT", lambda: frame_goal(nan_goal, "front")).message
    rear_with_goal = make(codec, role="rear")
    rear_with_goal.goal.extend([1.0, 0.0, 0.0])
    _expect("INVALID_ARGUMENT", lambda: frame_goal(rear_with_goal, "rear"))


@settings(max_examples=60, deadline=None)
@given(
    k=st.integers(1, 127),
    dtype=st.sampled_from(["float32", "float16"]),
    role=st.sampled_from(["front", "rear"]),
    gain=st.floats(-40, 40),
    slot=st.integers(0, 2**40),
    seed=st.integers(0, 2**64 - 1),
    x=st.floats(-1e3, 1e3),
    y=st.floats(-1e3, 1e3),
)
def test_frame_bits_is_serialized_size_without_stamp_and_emulation(
    codec, k, dtype, role, gain, slot, seed, x, y
) -> None:
    frame = make(codec, role=role, k=k, dtype=dtype, slot=slot, episode_seed=seed, pos=(x, y))
    assert frame.emulation.episode_seed == seed and frame_position(frame) == (x, y)
    before = frame_bits(frame)
    bare = make(codec, role=role, k=k, dtype=dtype, slot=slot, episode_seed=0)
    assert not bare.HasField("emulation") and frame_position(bare) is None
    assert before == frame_bits(bare) == len(bare.SerializeToString()) * 8
    assert before == frame_bits_for_k(role, k, dtype, slot)  # the size depends on k, not values
    assert len(frame.SerializeToString()) * 8 > before  # the bookkeeping is on the wire, not N_b
    frame.channel.gain_db = gain
    frame.channel.rate_bps = 1.2345e6
    frame.channel.bits_on_air = before
    frame.channel.t_up_s = 0.0123
    assert frame_bits(frame) == before  # stamping does not change the count
    cleared = edge_pb2.UplinkFrame()
    cleared.CopyFrom(frame)
    cleared.ClearField("channel")
    cleared.ClearField("emulation")
    assert frame_bits(frame) == len(cleared.SerializeToString()) * 8
    assert frame_bits(frame) > paper_bits(k, dtype)
    frame.channel.Clear()  # present but empty stamp: still the same count
    assert frame_bits(frame) == before


@pytest.mark.parametrize("dtype", ["float32", "float16"])
@pytest.mark.parametrize("k", [1, 6, 31, 32, 127])
@pytest.mark.parametrize("slot", [0, 1, 127, 128, 599])
def test_lean_frame_overhead_targets(codec: LsaCodec, dtype: str, k: int, slot: int) -> None:
    """Non-payload bytes per frame: <= 24 for the front (goal vector included), <= 16 rear."""
    for role, limit in (("front", 24), ("rear", 16)):
        frame = make(codec, role=role, k=k, dtype=dtype, slot=slot, pos=(3.0, -2.0))
        assert overhead_bits(frame) // 8 <= limit, (role, k, slot, overhead_bits(frame) // 8)
    kbits = {k2: frame_bits_for_k("rear", k2, dtype, slot) for k2 in (1, 127)}
    assert kbits[127] / kbits[1] > 25  # N_b moves with k (the paper's n_b k: 127x)


def test_frame_bits_for_k_refuses_bad_input() -> None:
    for bad in (dict(role="side", k=1), dict(role="rear", k=0), dict(role="rear", k=1, slot=-1)):
        with pytest.raises(ValueError):
            frame_bits_for_k(dtype="float32", **bad)


def test_paper_bits() -> None:
    assert paper_bits(127, "float32") == 4064 and paper_bits(19, "float16") == 304
    with pytest.raises(ValueError):
        paper_bits(3, "int8")


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_decode_good_frame(codec: LsaCodec, dtype: str) -> None:
    x = np.linspace(0.1, 0.9, 128, dtype=np.float32)
    frame = make(codec, k=30, dtype=dtype, x=x)
    out = decode_frame_latent(frame, codec, dtype, K_MIN, K_MAX)
    expected = codec.decode(codec.encode(x, 30), 30)
    assert out.shape == (128,) and out.dtype == np.float32
    np.testing.assert_allclose(out, expected, atol=0 if dtype == "float32" else 2e-3)


def test_binding_round_trips_through_metadata(codec: LsaCodec) -> None:
    b = binding(codec, role="rear", dtype="float16")
    md = list(b.metadata()) + [("user-agent", "grpc-python"), (MD_TOKEN, "second copy ignored")]
    assert StreamBinding.from_metadata(md) == b
    as_bytes = [(key, value.encode()) for key, value in b.metadata()]
    assert StreamBinding.from_metadata(as_bytes) == b


def test_bad_bindings_get_their_status(codec: LsaCodec) -> None:
    good = dict(binding(codec).metadata())

    def without(key: str, **replace: str):
        md = {k: v for k, v in {**good, **replace}.items() if k != key}
        return lambda: StreamBinding.from_metadata(list(md.items()))

    assert "Join" in _expect("UNAUTHENTICATED", without(MD_TOKEN)).message
    _expect("UNAUTHENTICATED", lambda: StreamBinding.from_metadata(None))
    _expect("INVALID_ARGUMENT", without(MD_PAIR))
    assert "role" in _expect("INVALID_ARGUMENT", without(MD_ROLE)).message
    _expect("INVALID_ARGUMENT", without("", **{MD_ROLE: "side"}))
    assert "dtype" in _expect("INVALID_ARGUMENT", without(MD_DTYPE)).message
    _expect("INVALID_ARGUMENT", without("", **{MD_DTYPE: "int8"}))


def test_codec_mismatch_is_failed_precondition(codec: LsaCodec) -> None:
    b = binding(codec)
    b.check_codec(codec)
    rng = np.random.default_rng(2)
    other = LsaCodec.fit(rng.random((400, 128)))
    err = _expect("FAILED_PRECONDITION", lambda: b.check_codec(other))
    assert codec.version in err.message and other.version in err.message
    prefix = PrefixCodec(codec.mean, np.ones(128))
    _expect("FAILED_PRECONDITION", lambda: b.check_codec(prefix))
    no_version = StreamBinding.from_metadata(
        [(k, v) for k, v in b.metadata() if k != MD_CODEC_VERSION]
    )
    _expect("FAILED_PRECONDITION", lambda: no_version.check_codec(codec))


def test_bad_frames_are_invalid_argument(codec: LsaCodec) -> None:
    def decode(f, dtype="float32"):
        return lambda: decode_frame_latent(f, codec, dtype, K_MIN, K_MAX)

    for k in (0, 128, 1000):
        f = make(codec, k=20)
        f.k = k
        assert "k must be in 1..127" in _expect("INVALID_ARGUMENT", decode(f)).message
    f = make(codec, k=20)
    f.payload = f.payload[:-4]
    assert "76 bytes but k=20" in _expect("INVALID_ARGUMENT", decode(f)).message
    f = make(codec, k=20, dtype="float16")  # a float16 payload on a float32 stream: half size
    _expect("INVALID_ARGUMENT", decode(f, "float32"))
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
