"""The one place UplinkFrames are built, sized and checked.

The UGV client builds frames here, the proxy and the in-process training env size them here (so
both count the same bits), and the edge checks and decodes them here. ``FrameError`` carries a
gRPC status-code *name* so the edge can map it to ``grpc.StatusCode[name]`` without the core
depending on server code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from ugvedge.codec import CodecError, LsaCodec, PrefixCodec
from ugvedge.config import ROLES
from ugvedge.payload import BITS_PER_VALUE, pack_payload, unpack_payload
from ugvedge.v1 import common_pb2, edge_pb2

SESSION_TOKEN_CHARS = 32  # tokens are secrets.token_urlsafe(24)

StatusName = Literal["INVALID_ARGUMENT", "FAILED_PRECONDITION", "UNAUTHENTICATED", "NOT_FOUND"]

_ROLE_TO_PROTO: dict[str, int] = {"front": common_pb2.ROLE_FRONT, "rear": common_pb2.ROLE_REAR}
_PROTO_TO_ROLE: dict[int, str] = {v: k for k, v in _ROLE_TO_PROTO.items()}
_DTYPE_TO_PROTO: dict[str, int] = {
    "float32": edge_pb2.DTYPE_FLOAT32,
    "float16": edge_pb2.DTYPE_FLOAT16,
}
_PROTO_TO_DTYPE: dict[int, str] = {v: k for k, v in _DTYPE_TO_PROTO.items()}
_CHANNEL_FIELD_TAG_BYTES = 1  # field 12, wire type 2: one-byte tag
_EPISODE_SEED_TAG_BYTES = 1  # field 13, wire type 0: one-byte tag


class FrameError(Exception):
    """A frame the edge must refuse; ``code`` is a grpc.StatusCode name."""

    def __init__(self, code: StatusName, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code: StatusName = code
        self.message = message


# -- enum mappings -------------------------------------------------------------------------------
def role_to_proto(role: str) -> int:
    """Role string ("front"/"rear") -> Role.ROLE_FRONT/ROLE_REAR."""
    try:
        return _ROLE_TO_PROTO[role]
    except KeyError:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}") from None


def role_from_proto(value: int) -> str:
    """Role enum -> "front"/"rear"; FrameError(INVALID_ARGUMENT) for ROLE_UNSPECIFIED/unknown."""
    try:
        return _PROTO_TO_ROLE[int(value)]
    except KeyError:
        raise FrameError(
            "INVALID_ARGUMENT", f"role must be ROLE_FRONT or ROLE_REAR, got {value}"
        ) from None


def dtype_to_proto(dtype: str) -> int:
    try:
        return _DTYPE_TO_PROTO[dtype]
    except KeyError:
        raise ValueError(f"dtype must be one of {sorted(_DTYPE_TO_PROTO)}, got {dtype!r}") from None


def dtype_from_proto(value: int) -> str:
    try:
        return _PROTO_TO_DTYPE[int(value)]
    except KeyError:
        raise FrameError(
            "INVALID_ARGUMENT", f"payload dtype must be DTYPE_FLOAT32 or DTYPE_FLOAT16, got {value}"
        ) from None


# -- building ------------------------------------------------------------------------------------
def build_uplink_frame(
    *,
    token: str,
    pair_id: str,
    role: str,
    slot: int,
    latent_z: np.ndarray,
    k: int,
    codec: LsaCodec | PrefixCodec,
    dtype: str,
    goal: Sequence[float] | None,
    scan_time_s: float,
    episode_seed: int,
) -> edge_pb2.UplinkFrame:
    """A frame carrying ``latent_z`` (the k codec coefficients). The goal vector (distance,
    bearing, heading error) is the front UGV's localization: required for the front, refused for
    the rear. ``episode_seed`` is the world's layout seed of the scan's episode (0 for frames of
    no episode: replayed traces, benchmarks); the proxy keys the channel by it. The ChannelStamp
    is left empty for the proxy to fill."""
    role_enum = role_to_proto(role)
    if not 1 <= k <= codec.latent_dim:
        raise ValueError(f"k must be in 1..{codec.latent_dim}, got {k}")
    z = np.asarray(latent_z)
    if z.shape != (k,):
        raise ValueError(f"latent_z must have shape ({k},) for k={k}, got {z.shape}")
    if slot < 0:
        raise ValueError(f"slot must be >= 0, got {slot}")
    if not 0 <= int(episode_seed) < 2**64:
        raise ValueError(f"episode_seed must be a uint64, got {episode_seed}")
    frame = edge_pb2.UplinkFrame(
        session_token=token,
        pair_id=pair_id,
        role=role_enum,  # type: ignore[arg-type]
        slot=int(slot),
        k=int(k),
        payload=pack_payload(z, dtype),
        dtype=dtype_to_proto(dtype),  # type: ignore[arg-type]
        codec_id=codec.codec_id,
        codec_version=codec.version,
        scan_time_s=float(scan_time_s),
        episode_seed=int(episode_seed),
    )
    if role == "front":
        if goal is None:
            raise ValueError("the front UGV's frame must carry its goal vector")
        frame.goal.CopyFrom(_goal_message(goal))
    elif goal is not None:
        raise ValueError("only the front UGV sends a goal vector; pass goal=None for the rear")
    return frame


def _goal_message(goal: Sequence[float]) -> common_pb2.GoalVector:
    values = [float(v) for v in goal]
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"goal must be 3 finite floats (distance, bearing, heading), got {goal!r}")
    return common_pb2.GoalVector(
        distance_m=values[0], bearing_rad=values[1], heading_error_rad=values[2]
    )


# -- sizing --------------------------------------------------------------------------------------
def frame_bits(frame: edge_pb2.UplinkFrame) -> int:
    """The frame's real serialized size in bits with its ChannelStamp and episode_seed cleared:
    the N_b of T_up. Both are the emulator's bookkeeping, not what a UGV's radio would carry: the
    stamp is excluded so the bits are the same before and after the proxy stamps them, the
    episode seed so a frame's size (and T_up) does not depend on which layout seed an episode has
    (tag + varint: none for 0, else 2 to 11 bytes) and stays what it was before the field."""
    size = frame.ByteSize()
    if frame.HasField("channel"):
        n = frame.channel.ByteSize()
        size -= _CHANNEL_FIELD_TAG_BYTES + _varint_len(n) + n
    if frame.episode_seed:
        size -= _EPISODE_SEED_TAG_BYTES + _varint_len(frame.episode_seed)
    return size * 8


def _varint_len(n: int) -> int:
    length = 1
    while n >= 0x80:
        n >>= 7
        length += 1
    return length


def paper_bits(k: int, dtype: str) -> int:
    """The paper's count n_b * k (payload only), reported beside ``frame_bits``."""
    if dtype not in BITS_PER_VALUE:
        raise ValueError(f"dtype must be one of {sorted(BITS_PER_VALUE)}, got {dtype!r}")
    return BITS_PER_VALUE[dtype] * int(k)


# -- checking ------------------------------------------------------------------------------------
def check_frame_codec(frame: edge_pb2.UplinkFrame, codec: LsaCodec | PrefixCodec) -> None:
    """FAILED_PRECONDITION if the frame was encoded with another codec or basis than ours."""
    if frame.codec_id != codec.codec_id or frame.codec_version != codec.version:
        raise FrameError(
            "FAILED_PRECONDITION",
            f"frame uses codec {frame.codec_id or '?'}@{frame.codec_version or '?'} but the edge "
            f"holds {codec.codec_id}@{codec.version}; fetch the matching basis (Join reply)",
        )


def frame_latent_z(frame: edge_pb2.UplinkFrame, k_min: int, k_max: int) -> np.ndarray:
    """The frame's k coefficients after checking k, dtype, payload length and finiteness."""
    k = int(frame.k)
    if not k_min <= k <= k_max:
        raise FrameError("INVALID_ARGUMENT", f"k must be in {k_min}..{k_max}, got {k}")
    dtype = dtype_from_proto(frame.dtype)
    try:
        return unpack_payload(frame.payload, k, dtype)
    except CodecError as exc:
        raise FrameError("INVALID_ARGUMENT", str(exc)) from None


def decode_frame_latent(
    frame: edge_pb2.UplinkFrame, codec: LsaCodec | PrefixCodec, k_min: int, k_max: int
) -> np.ndarray:
    """Check a frame and decompress it to the (latent_dim,) float32 x~."""
    check_frame_codec(frame, codec)
    z = frame_latent_z(frame, k_min, k_max)  # (k,) float32, finite
    k = z.shape[0]
    if k > codec.latent_dim:
        raise FrameError(
            "INVALID_ARGUMENT", f"k={k} exceeds the codec's latent_dim {codec.latent_dim}"
        )
    return codec.decode_checked(z, k)


def frame_goal(frame: edge_pb2.UplinkFrame) -> tuple[float, float, float] | None:
    """The goal vector of a front frame (INVALID_ARGUMENT if missing or non-finite); None for the
    rear."""
    role = role_from_proto(frame.role)
    if role != "front":
        return None
    if not frame.HasField("goal"):
        raise FrameError("INVALID_ARGUMENT", "the front UGV's frame must carry a goal vector")
    g = frame.goal
    values = (float(g.distance_m), float(g.bearing_rad), float(g.heading_error_rad))
    if not all(math.isfinite(v) for v in values):
        raise FrameError("INVALID_ARGUMENT", f"goal vector must be finite, got {values}")
    return values
