"""The one place UplinkFrames are built, sized and checked, and Control streams are bound.

The UGV client builds frames here, the proxy and the in-process training env size them here (so
both count the same bits), and the edge checks and decodes them here. ``FrameError`` carries a
gRPC status-code *name* so the edge can map it to ``grpc.StatusCode[name]`` without the core
depending on server code.

A frame carries only what changes every slot (slot, k, payload, the front's goal). What is fixed
for a session — token, pair, role, codec id and version, payload dtype — is a ``StreamBinding``,
sent once as the Control stream's metadata: repeated on every frame it would be ~750 of a k = 6
front frame's ~940 bits, and N_b would hardly move with k.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ugvedge.codec import CodecError, LsaCodec, PrefixCodec
from ugvedge.config import ROLES
from ugvedge.payload import BITS_PER_VALUE, pack_payload, unpack_payload, wire_dtype
from ugvedge.v1 import common_pb2, edge_pb2

SESSION_TOKEN_CHARS = 32  # tokens are secrets.token_urlsafe(24)

StatusName = Literal["INVALID_ARGUMENT", "FAILED_PRECONDITION", "UNAUTHENTICATED", "NOT_FOUND"]

_ROLE_TO_PROTO: dict[str, int] = {"front": common_pb2.ROLE_FRONT, "rear": common_pb2.ROLE_REAR}
_PROTO_TO_ROLE: dict[int, str] = {v: k for k, v in _ROLE_TO_PROTO.items()}
_BOOKKEEPING_FIELDS = ("channel", "emulation")  # fields 14 and 15: one-byte tags
GOAL_VALUES = 3  # distance_m, bearing_rad, heading_error_rad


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


# -- stream binding ------------------------------------------------------------------------------
MD_TOKEN = "ugvedge-session"
MD_PAIR = "ugvedge-pair"
MD_ROLE = "ugvedge-role"
MD_CODEC = "ugvedge-codec"
MD_CODEC_VERSION = "ugvedge-codec-version"
MD_DTYPE = "ugvedge-dtype"
_MD_KEYS = (MD_TOKEN, MD_PAIR, MD_ROLE, MD_CODEC, MD_CODEC_VERSION, MD_DTYPE)


@dataclass(frozen=True, slots=True)
class StreamBinding:
    """What a Control stream's frames share: sent once, as the stream's gRPC metadata.

    The proxy reads ``pair_id`` and ``role`` from it (whose uplink a frame travels on) and
    passes it on; the edge checks all of it when the stream opens."""

    token: str
    pair_id: str
    role: str
    codec_id: str
    codec_version: str
    dtype: str

    def metadata(self) -> tuple[tuple[str, str], ...]:
        return (
            (MD_TOKEN, self.token),
            (MD_PAIR, self.pair_id),
            (MD_ROLE, self.role),
            (MD_CODEC, self.codec_id),
            (MD_CODEC_VERSION, self.codec_version),
            (MD_DTYPE, self.dtype),
        )

    @classmethod
    def from_metadata(cls, metadata: Iterable[tuple[str, str | bytes]] | None) -> StreamBinding:
        """Parse a stream's metadata. FrameError: UNAUTHENTICATED without a session token,
        INVALID_ARGUMENT for a missing or malformed pair, role or dtype (the codec is checked
        against the edge's own by ``check_codec``)."""
        md: dict[str, str] = {}
        for item in metadata or ():
            key, value = str(item[0]).lower(), item[1]
            if key in _MD_KEYS and key not in md:
                md[key] = value.decode("utf-8", "replace") if isinstance(value, bytes) else value
        if not md.get(MD_TOKEN):
            raise FrameError(
                "UNAUTHENTICATED",
                f"the Control stream's metadata carries no {MD_TOKEN!r}; call Join and open the "
                "stream with the session's binding (ugvedge.frames.StreamBinding)",
            )
        if not md.get(MD_PAIR):
            raise FrameError(
                "INVALID_ARGUMENT", f"the Control stream's metadata has no {MD_PAIR!r}"
            )
        role = md.get(MD_ROLE, "")
        if role not in ROLES:
            raise FrameError(
                "INVALID_ARGUMENT", f"metadata {MD_ROLE!r} must be one of {ROLES}, got {role!r}"
            )
        dtype = md.get(MD_DTYPE, "")
        if dtype not in BITS_PER_VALUE:
            raise FrameError(
                "INVALID_ARGUMENT",
                f"metadata {MD_DTYPE!r} must be one of {sorted(BITS_PER_VALUE)}, got {dtype!r}",
            )
        return cls(
            token=md[MD_TOKEN],
            pair_id=md[MD_PAIR],
            role=role,
            codec_id=md.get(MD_CODEC, ""),
            codec_version=md.get(MD_CODEC_VERSION, ""),
            dtype=dtype,
        )

    def check_codec(self, codec: LsaCodec | PrefixCodec) -> None:
        """FAILED_PRECONDITION if the stream encodes with another codec or basis than ours."""
        if self.codec_id != codec.codec_id or self.codec_version != codec.version:
            raise FrameError(
                "FAILED_PRECONDITION",
                f"stream uses codec {self.codec_id or '?'}@{self.codec_version or '?'} but the "
                f"edge holds {codec.codec_id}@{codec.version}; fetch the matching basis (Join "
                "reply)",
            )


# -- building ------------------------------------------------------------------------------------
def build_uplink_frame(
    *,
    role: str,
    slot: int,
    latent_z: np.ndarray,
    dtype: str,
    goal: Sequence[float] | None,
    episode_seed: int = 0,
    position_xy: Sequence[float] | None = None,
) -> edge_pb2.UplinkFrame:
    """A frame carrying ``latent_z`` (the k codec coefficients, k = its length). The goal vector
    (distance, bearing, heading error) is the front UGV's localization: required for the front,
    refused for the rear. ``episode_seed`` (the world's layout seed of the scan's episode; 0 for
    frames of no episode: replayed traces, benchmarks) and ``position_xy`` (the UGV's true
    position, for the emulator's rayleigh mode) ride in ``emulation``, which N_b does not count.
    The ChannelStamp is left empty for the proxy to fill."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    z = np.asarray(latent_z)
    if z.ndim != 1 or z.shape[0] < 1:
        raise ValueError(f"latent_z must be a non-empty 1-D array, got shape {z.shape}")
    if slot < 0:
        raise ValueError(f"slot must be >= 0, got {slot}")
    if not 0 <= int(episode_seed) < 2**64:
        raise ValueError(f"episode_seed must be a uint64, got {episode_seed}")
    frame = edge_pb2.UplinkFrame()
    frame.slot = int(slot)
    frame.k = int(z.shape[0])
    frame.payload = pack_payload(z, dtype)
    if role == "front":
        if goal is None:
            raise ValueError("the front UGV's frame must carry its goal vector")
        frame.goal.extend(_goal_values(goal))
    elif goal is not None:
        raise ValueError("only the front UGV sends a goal vector; pass goal=None for the rear")
    if episode_seed:
        frame.emulation.episode_seed = int(episode_seed)
    if position_xy is not None:
        x, y = (float(v) for v in position_xy)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"position_xy must be finite, got {position_xy!r}")
        frame.emulation.position.x_m = x
        frame.emulation.position.y_m = y
    return frame


def _goal_values(goal: Sequence[float]) -> list[float]:
    values = [float(v) for v in goal]
    if len(values) != GOAL_VALUES or not all(math.isfinite(v) for v in values):
        raise ValueError(f"goal must be 3 finite floats (distance, bearing, heading), got {goal!r}")
    return values


# -- sizing --------------------------------------------------------------------------------------
def frame_bits(frame: edge_pb2.UplinkFrame) -> int:
    """The frame's real serialized size in bits without its ChannelStamp and Emulation: the N_b
    of T_up. Both are the emulator's bookkeeping, not what a UGV's radio would carry: the stamp
    is excluded so the bits are the same before and after the proxy stamps them, the emulation
    fields so a frame's size (and T_up) does not depend on the layout seed or where the UGV is."""
    size = frame.ByteSize()
    for name in _BOOKKEEPING_FIELDS:
        if frame.HasField(name):
            n = getattr(frame, name).ByteSize()
            size -= 1 + _varint_len(n) + n
    return size * 8


def frame_bits_for_k(role: str, k: int, dtype: str, slot: int = 0) -> int:
    """N_b of a ``role`` frame with ``k`` payload values in ``slot`` (its size depends on k, the
    role — the front's goal — and the slot number's varint, never on the values): what a k
    strategy that budgets T_up needs before any frame is built."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if slot < 0:
        raise ValueError(f"slot must be >= 0, got {slot}")
    payload = int(k) * wire_dtype(dtype).itemsize
    size = (1 + _varint_len(slot) if slot else 0) + 1 + _varint_len(int(k))
    size += 1 + _varint_len(payload) + payload
    if role == "front":
        size += 1 + _varint_len(4 * GOAL_VALUES) + 4 * GOAL_VALUES
    return size * 8


def overhead_bits(frame: edge_pb2.UplinkFrame) -> int:
    """N_b minus the payload values' own bits: what the frame spends on anything but z."""
    return frame_bits(frame) - 8 * len(frame.payload)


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
def frame_latent_z(frame: edge_pb2.UplinkFrame, dtype: str, k_min: int, k_max: int) -> np.ndarray:
    """The frame's k coefficients after checking k, payload length and finiteness."""
    k = int(frame.k)
    if not k_min <= k <= k_max:
        raise FrameError("INVALID_ARGUMENT", f"k must be in {k_min}..{k_max}, got {k}")
    try:
        return unpack_payload(frame.payload, k, dtype)
    except CodecError as exc:
        raise FrameError("INVALID_ARGUMENT", str(exc)) from None


def decode_frame_latent(
    frame: edge_pb2.UplinkFrame,
    codec: LsaCodec | PrefixCodec,
    dtype: str,
    k_min: int,
    k_max: int,
) -> np.ndarray:
    """Check a frame of a stream bound to ``codec`` and ``dtype`` and decompress it to the
    (latent_dim,) float32 x~."""
    z = frame_latent_z(frame, dtype, k_min, k_max)  # (k,) float32, finite
    k = z.shape[0]
    if k > codec.latent_dim:
        raise FrameError(
            "INVALID_ARGUMENT", f"k={k} exceeds the codec's latent_dim {codec.latent_dim}"
        )
    return codec.decode_checked(z, k)


def frame_goal(frame: edge_pb2.UplinkFrame, role: str) -> tuple[float, float, float] | None:
    """The goal vector of a front frame (INVALID_ARGUMENT if missing, malformed or non-finite);
    None for the rear, whose frame must carry none."""
    g = frame.goal
    if role != "front":
        if len(g):
            raise FrameError("INVALID_ARGUMENT", "only the front UGV sends a goal vector")
        return None
    if len(g) != GOAL_VALUES:
        raise FrameError(
            "INVALID_ARGUMENT",
            f"the front UGV's frame must carry its goal vector ({GOAL_VALUES} floats: distance, "
            f"bearing, heading error), got {len(g)} values",
        )
    values = (float(g[0]), float(g[1]), float(g[2]))
    if not all(math.isfinite(v) for v in values):
        raise FrameError("INVALID_ARGUMENT", f"goal vector must be finite, got {values}")
    return values


def frame_position(frame: edge_pb2.UplinkFrame) -> tuple[float, float] | None:
    """The UGV's true position the frame's emulation bookkeeping carries, if any."""
    if not frame.HasField("emulation") or not frame.emulation.HasField("position"):
        return None
    p = frame.emulation.position
    return float(p.x_m), float(p.y_m)
