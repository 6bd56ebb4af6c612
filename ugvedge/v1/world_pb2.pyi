from ugvedge.v1 import common_pb2 as _common_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ResetRequest(_message.Message):
    __slots__ = ("seed",)
    SEED_FIELD_NUMBER: _ClassVar[int]
    seed: int
    def __init__(self, seed: _Optional[int] = ...) -> None: ...

class ScanRequest(_message.Message):
    __slots__ = ("role", "slot")
    ROLE_FIELD_NUMBER: _ClassVar[int]
    SLOT_FIELD_NUMBER: _ClassVar[int]
    role: _common_pb2.Role
    slot: int
    def __init__(self, role: _Optional[_Union[_common_pb2.Role, str]] = ..., slot: _Optional[int] = ...) -> None: ...

class ScanReply(_message.Message):
    __slots__ = ("slot", "sim_time_s", "num_points", "points", "goal", "position")
    SLOT_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    slot: int
    sim_time_s: float
    num_points: int
    points: bytes
    goal: _common_pb2.GoalVector
    position: _common_pb2.Position
    def __init__(self, slot: _Optional[int] = ..., sim_time_s: _Optional[float] = ..., num_points: _Optional[int] = ..., points: _Optional[bytes] = ..., goal: _Optional[_Union[_common_pb2.GoalVector, _Mapping]] = ..., position: _Optional[_Union[_common_pb2.Position, _Mapping]] = ...) -> None: ...

class DriveRequest(_message.Message):
    __slots__ = ("role", "slot", "command", "apply_delay_s")
    ROLE_FIELD_NUMBER: _ClassVar[int]
    SLOT_FIELD_NUMBER: _ClassVar[int]
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    APPLY_DELAY_S_FIELD_NUMBER: _ClassVar[int]
    role: _common_pb2.Role
    slot: int
    command: _common_pb2.Command
    apply_delay_s: float
    def __init__(self, role: _Optional[_Union[_common_pb2.Role, str]] = ..., slot: _Optional[int] = ..., command: _Optional[_Union[_common_pb2.Command, _Mapping]] = ..., apply_delay_s: _Optional[float] = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ("wait_for_slot", "timeout_s", "episode")
    WAIT_FOR_SLOT_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    wait_for_slot: int
    timeout_s: float
    episode: int
    def __init__(self, wait_for_slot: _Optional[int] = ..., timeout_s: _Optional[float] = ..., episode: _Optional[int] = ...) -> None: ...

class WorldStatus(_message.Message):
    __slots__ = ("episode", "seed", "slot", "sim_time_s", "done", "outcome", "reason", "shm_key", "stale_commands")
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SLOT_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SHM_KEY_FIELD_NUMBER: _ClassVar[int]
    STALE_COMMANDS_FIELD_NUMBER: _ClassVar[int]
    episode: int
    seed: int
    slot: int
    sim_time_s: float
    done: bool
    outcome: str
    reason: str
    shm_key: int
    stale_commands: int
    def __init__(self, episode: _Optional[int] = ..., seed: _Optional[int] = ..., slot: _Optional[int] = ..., sim_time_s: _Optional[float] = ..., done: _Optional[bool] = ..., outcome: _Optional[str] = ..., reason: _Optional[str] = ..., shm_key: _Optional[int] = ..., stale_commands: _Optional[int] = ...) -> None: ...
