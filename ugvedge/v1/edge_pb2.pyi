from ugvedge.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class JoinRequest(_message.Message):
    __slots__ = ("pair_id", "role", "client_version", "encoder_version")
    PAIR_ID_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    CLIENT_VERSION_FIELD_NUMBER: _ClassVar[int]
    ENCODER_VERSION_FIELD_NUMBER: _ClassVar[int]
    pair_id: str
    role: _common_pb2.Role
    client_version: str
    encoder_version: str
    def __init__(self, pair_id: _Optional[str] = ..., role: _Optional[_Union[_common_pb2.Role, str]] = ..., client_version: _Optional[str] = ..., encoder_version: _Optional[str] = ...) -> None: ...

class JoinReply(_message.Message):
    __slots__ = ("session_token", "codec_id", "codec_version", "initial_k", "strategy", "latent_dim")
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    CODEC_ID_FIELD_NUMBER: _ClassVar[int]
    CODEC_VERSION_FIELD_NUMBER: _ClassVar[int]
    INITIAL_K_FIELD_NUMBER: _ClassVar[int]
    STRATEGY_FIELD_NUMBER: _ClassVar[int]
    LATENT_DIM_FIELD_NUMBER: _ClassVar[int]
    session_token: str
    codec_id: str
    codec_version: str
    initial_k: int
    strategy: str
    latent_dim: int
    def __init__(self, session_token: _Optional[str] = ..., codec_id: _Optional[str] = ..., codec_version: _Optional[str] = ..., initial_k: _Optional[int] = ..., strategy: _Optional[str] = ..., latent_dim: _Optional[int] = ...) -> None: ...

class ChannelStamp(_message.Message):
    __slots__ = ("gain_db", "rate_bps", "bits_on_air", "t_up_s")
    GAIN_DB_FIELD_NUMBER: _ClassVar[int]
    RATE_BPS_FIELD_NUMBER: _ClassVar[int]
    BITS_ON_AIR_FIELD_NUMBER: _ClassVar[int]
    T_UP_S_FIELD_NUMBER: _ClassVar[int]
    gain_db: float
    rate_bps: float
    bits_on_air: int
    t_up_s: float
    def __init__(self, gain_db: _Optional[float] = ..., rate_bps: _Optional[float] = ..., bits_on_air: _Optional[int] = ..., t_up_s: _Optional[float] = ...) -> None: ...

class UplinkFrame(_message.Message):
    __slots__ = ("slot", "k", "payload", "goal", "channel", "emulation")
    SLOT_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    EMULATION_FIELD_NUMBER: _ClassVar[int]
    slot: int
    k: int
    payload: bytes
    goal: _containers.RepeatedScalarFieldContainer[float]
    channel: ChannelStamp
    emulation: Emulation
    def __init__(self, slot: _Optional[int] = ..., k: _Optional[int] = ..., payload: _Optional[bytes] = ..., goal: _Optional[_Iterable[float]] = ..., channel: _Optional[_Union[ChannelStamp, _Mapping]] = ..., emulation: _Optional[_Union[Emulation, _Mapping]] = ...) -> None: ...

class Emulation(_message.Message):
    __slots__ = ("episode_seed", "position")
    EPISODE_SEED_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    episode_seed: int
    position: _common_pb2.Position
    def __init__(self, episode_seed: _Optional[int] = ..., position: _Optional[_Union[_common_pb2.Position, _Mapping]] = ...) -> None: ...

class Downlink(_message.Message):
    __slots__ = ("slot", "command", "next_k", "t_up_s", "stop", "stop_reason")
    SLOT_FIELD_NUMBER: _ClassVar[int]
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    NEXT_K_FIELD_NUMBER: _ClassVar[int]
    T_UP_S_FIELD_NUMBER: _ClassVar[int]
    STOP_FIELD_NUMBER: _ClassVar[int]
    STOP_REASON_FIELD_NUMBER: _ClassVar[int]
    slot: int
    command: _common_pb2.Command
    next_k: int
    t_up_s: float
    stop: bool
    stop_reason: str
    def __init__(self, slot: _Optional[int] = ..., command: _Optional[_Union[_common_pb2.Command, _Mapping]] = ..., next_k: _Optional[int] = ..., t_up_s: _Optional[float] = ..., stop: _Optional[bool] = ..., stop_reason: _Optional[str] = ...) -> None: ...

class EpisodeReport(_message.Message):
    __slots__ = ("session_token", "pair_id", "seed", "outcome", "reason", "slots", "sim_time_s")
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    PAIR_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SLOTS_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    session_token: str
    pair_id: str
    seed: int
    outcome: str
    reason: str
    slots: int
    sim_time_s: float
    def __init__(self, session_token: _Optional[str] = ..., pair_id: _Optional[str] = ..., seed: _Optional[int] = ..., outcome: _Optional[str] = ..., reason: _Optional[str] = ..., slots: _Optional[int] = ..., sim_time_s: _Optional[float] = ...) -> None: ...

class EpisodeAck(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: int
    def __init__(self, episode_id: _Optional[int] = ...) -> None: ...
