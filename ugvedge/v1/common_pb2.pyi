from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class Role(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROLE_UNSPECIFIED: _ClassVar[Role]
    ROLE_FRONT: _ClassVar[Role]
    ROLE_REAR: _ClassVar[Role]
ROLE_UNSPECIFIED: Role
ROLE_FRONT: Role
ROLE_REAR: Role

class Command(_message.Message):
    __slots__ = ("linear_mps", "angular_radps")
    LINEAR_MPS_FIELD_NUMBER: _ClassVar[int]
    ANGULAR_RADPS_FIELD_NUMBER: _ClassVar[int]
    linear_mps: float
    angular_radps: float
    def __init__(self, linear_mps: _Optional[float] = ..., angular_radps: _Optional[float] = ...) -> None: ...

class GoalVector(_message.Message):
    __slots__ = ("distance_m", "bearing_rad", "heading_error_rad")
    DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    BEARING_RAD_FIELD_NUMBER: _ClassVar[int]
    HEADING_ERROR_RAD_FIELD_NUMBER: _ClassVar[int]
    distance_m: float
    bearing_rad: float
    heading_error_rad: float
    def __init__(self, distance_m: _Optional[float] = ..., bearing_rad: _Optional[float] = ..., heading_error_rad: _Optional[float] = ...) -> None: ...

class Position(_message.Message):
    __slots__ = ("x_m", "y_m")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    x_m: float
    y_m: float
    def __init__(self, x_m: _Optional[float] = ..., y_m: _Optional[float] = ...) -> None: ...
