from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Prior(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PRIOR_UNSPECIFIED: _ClassVar[Prior]
    PRIOR_DEPTH_SENSOR: _ClassVar[Prior]
    PRIOR_VGGT: _ClassVar[Prior]
    PRIOR_REFERENCE: _ClassVar[Prior]

class Preset(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PRESET_UNSPECIFIED: _ClassVar[Preset]
    PRESET_FAST: _ClassVar[Preset]
    PRESET_PAPER: _ClassVar[Preset]

class Overload(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OVERLOAD_UNSPECIFIED: _ClassVar[Overload]
    OVERLOAD_BLOCK: _ClassVar[Overload]
    OVERLOAD_SKIP_KEYFRAMES: _ClassVar[Overload]

class SessionState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SESSION_STATE_UNSPECIFIED: _ClassVar[SessionState]
    SESSION_STATE_CREATED: _ClassVar[SessionState]
    SESSION_STATE_ACTIVE: _ClassVar[SessionState]
    SESSION_STATE_CLOSING: _ClassVar[SessionState]
    SESSION_STATE_CLOSED: _ClassVar[SessionState]
    SESSION_STATE_FAILED: _ClassVar[SessionState]
    SESSION_STATE_INTERRUPTED: _ClassVar[SessionState]
PRIOR_UNSPECIFIED: Prior
PRIOR_DEPTH_SENSOR: Prior
PRIOR_VGGT: Prior
PRIOR_REFERENCE: Prior
PRESET_UNSPECIFIED: Preset
PRESET_FAST: Preset
PRESET_PAPER: Preset
OVERLOAD_UNSPECIFIED: Overload
OVERLOAD_BLOCK: Overload
OVERLOAD_SKIP_KEYFRAMES: Overload
SESSION_STATE_UNSPECIFIED: SessionState
SESSION_STATE_CREATED: SessionState
SESSION_STATE_ACTIVE: SessionState
SESSION_STATE_CLOSING: SessionState
SESSION_STATE_CLOSED: SessionState
SESSION_STATE_FAILED: SessionState
SESSION_STATE_INTERRUPTED: SessionState

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class SessionLimits(_message.Message):
    __slots__ = ("max_gaussians", "max_frame_bytes", "idle_timeout_s")
    MAX_GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAME_BYTES_FIELD_NUMBER: _ClassVar[int]
    IDLE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    max_gaussians: int
    max_frame_bytes: int
    idle_timeout_s: int
    def __init__(self, max_gaussians: _Optional[int] = ..., max_frame_bytes: _Optional[int] = ..., idle_timeout_s: _Optional[int] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("request_id", "prior", "intrinsics", "preset", "limits", "name", "overload", "max_pending_keyframes", "max_held_keyframes")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    PRIOR_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    OVERLOAD_FIELD_NUMBER: _ClassVar[int]
    MAX_PENDING_KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    MAX_HELD_KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    prior: Prior
    intrinsics: Intrinsics
    preset: Preset
    limits: SessionLimits
    name: str
    overload: Overload
    max_pending_keyframes: int
    max_held_keyframes: int
    def __init__(self, request_id: _Optional[str] = ..., prior: _Optional[_Union[Prior, str]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., preset: _Optional[_Union[Preset, str]] = ..., limits: _Optional[_Union[SessionLimits, _Mapping]] = ..., name: _Optional[str] = ..., overload: _Optional[_Union[Overload, str]] = ..., max_pending_keyframes: _Optional[int] = ..., max_held_keyframes: _Optional[int] = ...) -> None: ...

class CreateSessionResponse(_message.Message):
    __slots__ = ("session_id", "session_token", "session")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    session_token: str
    session: SessionInfo
    def __init__(self, session_id: _Optional[str] = ..., session_token: _Optional[str] = ..., session: _Optional[_Union[SessionInfo, _Mapping]] = ...) -> None: ...

class StreamFramesRequest(_message.Message):
    __slots__ = ("open", "frame")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    open: OpenStream
    frame: Frame
    def __init__(self, open: _Optional[_Union[OpenStream, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ...) -> None: ...

class OpenStream(_message.Message):
    __slots__ = ("session_id", "session_token")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    session_token: str
    def __init__(self, session_id: _Optional[str] = ..., session_token: _Optional[str] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw_rgb8")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_RGB8_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw_rgb8: RawRgb8
    def __init__(self, encoded: _Optional[bytes] = ..., raw_rgb8: _Optional[_Union[RawRgb8, _Mapping]] = ...) -> None: ...

class RawRgb8(_message.Message):
    __slots__ = ("width", "height", "data")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    data: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Depth(_message.Message):
    __slots__ = ("png16", "raw_f32")
    PNG16_FIELD_NUMBER: _ClassVar[int]
    RAW_F32_FIELD_NUMBER: _ClassVar[int]
    png16: Png16Depth
    raw_f32: RawDepthF32
    def __init__(self, png16: _Optional[_Union[Png16Depth, _Mapping]] = ..., raw_f32: _Optional[_Union[RawDepthF32, _Mapping]] = ...) -> None: ...

class Png16Depth(_message.Message):
    __slots__ = ("png", "scale")
    PNG_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    png: bytes
    scale: float
    def __init__(self, png: _Optional[bytes] = ..., scale: _Optional[float] = ...) -> None: ...

class RawDepthF32(_message.Message):
    __slots__ = ("width", "height", "data")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    data: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("sequence", "timestamp", "image", "depth", "intrinsics")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    timestamp: float
    image: Image
    depth: Depth
    intrinsics: Intrinsics
    def __init__(self, sequence: _Optional[int] = ..., timestamp: _Optional[float] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., depth: _Optional[_Union[Depth, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")
    TX_FIELD_NUMBER: _ClassVar[int]
    TY_FIELD_NUMBER: _ClassVar[int]
    TZ_FIELD_NUMBER: _ClassVar[int]
    QX_FIELD_NUMBER: _ClassVar[int]
    QY_FIELD_NUMBER: _ClassVar[int]
    QZ_FIELD_NUMBER: _ClassVar[int]
    QW_FIELD_NUMBER: _ClassVar[int]
    tx: float
    ty: float
    tz: float
    qx: float
    qy: float
    qz: float
    qw: float
    def __init__(self, tx: _Optional[float] = ..., ty: _Optional[float] = ..., tz: _Optional[float] = ..., qx: _Optional[float] = ..., qy: _Optional[float] = ..., qz: _Optional[float] = ..., qw: _Optional[float] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("sequence", "timestamp", "index", "pose", "keyframe", "tracking", "gaussians", "queue_depth", "dropped", "processing_ms", "map_full", "loops", "loop_closed", "loop_correction_ms", "keyframes_updated", "anchor_index", "mapping_lag", "keyframes_skipped", "keyframes_held", "keyframes_from_held")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    TRACKING_FIELD_NUMBER: _ClassVar[int]
    GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    PROCESSING_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_FULL_FIELD_NUMBER: _ClassVar[int]
    LOOPS_FIELD_NUMBER: _ClassVar[int]
    LOOP_CLOSED_FIELD_NUMBER: _ClassVar[int]
    LOOP_CORRECTION_MS_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_UPDATED_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_INDEX_FIELD_NUMBER: _ClassVar[int]
    MAPPING_LAG_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_SKIPPED_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_HELD_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FROM_HELD_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    timestamp: float
    index: int
    pose: Pose
    keyframe: bool
    tracking: str
    gaussians: int
    queue_depth: int
    dropped: int
    processing_ms: float
    map_full: bool
    loops: LoopClosure
    loop_closed: bool
    loop_correction_ms: float
    keyframes_updated: KeyframesUpdated
    anchor_index: int
    mapping_lag: int
    keyframes_skipped: int
    keyframes_held: int
    keyframes_from_held: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, sequence: _Optional[int] = ..., timestamp: _Optional[float] = ..., index: _Optional[int] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., keyframe: _Optional[bool] = ..., tracking: _Optional[str] = ..., gaussians: _Optional[int] = ..., queue_depth: _Optional[int] = ..., dropped: _Optional[int] = ..., processing_ms: _Optional[float] = ..., map_full: _Optional[bool] = ..., loops: _Optional[_Union[LoopClosure, _Mapping]] = ..., loop_closed: _Optional[bool] = ..., loop_correction_ms: _Optional[float] = ..., keyframes_updated: _Optional[_Union[KeyframesUpdated, _Mapping]] = ..., anchor_index: _Optional[int] = ..., mapping_lag: _Optional[int] = ..., keyframes_skipped: _Optional[int] = ..., keyframes_held: _Optional[int] = ..., keyframes_from_held: _Optional[_Iterable[int]] = ...) -> None: ...

class KeyframesUpdated(_message.Message):
    __slots__ = ("keyframes", "loop_closed", "mapped_indices")
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    LOOP_CLOSED_FIELD_NUMBER: _ClassVar[int]
    MAPPED_INDICES_FIELD_NUMBER: _ClassVar[int]
    keyframes: _containers.RepeatedCompositeFieldContainer[KeyframePose]
    loop_closed: bool
    mapped_indices: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, keyframes: _Optional[_Iterable[_Union[KeyframePose, _Mapping]]] = ..., loop_closed: _Optional[bool] = ..., mapped_indices: _Optional[_Iterable[int]] = ...) -> None: ...

class KeyframePose(_message.Message):
    __slots__ = ("index", "timestamp", "pose")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    index: int
    timestamp: float
    pose: Pose
    def __init__(self, index: _Optional[int] = ..., timestamp: _Optional[float] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ...) -> None: ...

class LoopClosure(_message.Message):
    __slots__ = ("found", "accepted", "rejected", "corrections", "max_correction_ms", "place_descriptor")
    FOUND_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    CORRECTIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_CORRECTION_MS_FIELD_NUMBER: _ClassVar[int]
    PLACE_DESCRIPTOR_FIELD_NUMBER: _ClassVar[int]
    found: int
    accepted: int
    rejected: int
    corrections: int
    max_correction_ms: float
    place_descriptor: str
    def __init__(self, found: _Optional[int] = ..., accepted: _Optional[int] = ..., rejected: _Optional[int] = ..., corrections: _Optional[int] = ..., max_correction_ms: _Optional[float] = ..., place_descriptor: _Optional[str] = ...) -> None: ...

class StreamFramesResponse(_message.Message):
    __slots__ = ("opened", "result", "gap")
    OPENED_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    GAP_FIELD_NUMBER: _ClassVar[int]
    opened: SessionInfo
    result: FrameResult
    gap: ResultsGap
    def __init__(self, opened: _Optional[_Union[SessionInfo, _Mapping]] = ..., result: _Optional[_Union[FrameResult, _Mapping]] = ..., gap: _Optional[_Union[ResultsGap, _Mapping]] = ...) -> None: ...

class ResultsGap(_message.Message):
    __slots__ = ("from_sequence", "to_sequence", "count")
    FROM_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TO_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    from_sequence: int
    to_sequence: int
    count: int
    def __init__(self, from_sequence: _Optional[int] = ..., to_sequence: _Optional[int] = ..., count: _Optional[int] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "request_id", "name", "state", "prior", "preset", "intrinsics", "frames_received", "frames_processed", "frames_dropped", "keyframes", "gaussians", "created_at", "last_activity_at", "log_path", "error", "limits", "map_full", "loops", "finishable", "stages")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    PRIOR_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    LAST_ACTIVITY_AT_FIELD_NUMBER: _ClassVar[int]
    LOG_PATH_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    MAP_FULL_FIELD_NUMBER: _ClassVar[int]
    LOOPS_FIELD_NUMBER: _ClassVar[int]
    FINISHABLE_FIELD_NUMBER: _ClassVar[int]
    STAGES_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    request_id: str
    name: str
    state: SessionState
    prior: Prior
    preset: Preset
    intrinsics: Intrinsics
    frames_received: int
    frames_processed: int
    frames_dropped: int
    keyframes: int
    gaussians: int
    created_at: float
    last_activity_at: float
    log_path: str
    error: str
    limits: SessionLimits
    map_full: bool
    loops: LoopClosure
    finishable: bool
    stages: Stages
    def __init__(self, session_id: _Optional[str] = ..., request_id: _Optional[str] = ..., name: _Optional[str] = ..., state: _Optional[_Union[SessionState, str]] = ..., prior: _Optional[_Union[Prior, str]] = ..., preset: _Optional[_Union[Preset, str]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., frames_received: _Optional[int] = ..., frames_processed: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., keyframes: _Optional[int] = ..., gaussians: _Optional[int] = ..., created_at: _Optional[float] = ..., last_activity_at: _Optional[float] = ..., log_path: _Optional[str] = ..., error: _Optional[str] = ..., limits: _Optional[_Union[SessionLimits, _Mapping]] = ..., map_full: _Optional[bool] = ..., loops: _Optional[_Union[LoopClosure, _Mapping]] = ..., finishable: _Optional[bool] = ..., stages: _Optional[_Union[Stages, _Mapping]] = ...) -> None: ...

class Stages(_message.Message):
    __slots__ = ("tracking_ms", "keyframe_selection_ms", "map_expansion_ms", "joint_optimization_ms", "prior_ms", "final_adjustment_ms", "loop_detection_ms", "pose_graph_ms", "global_adjustment_ms", "mapping_device_ms", "mapping_wait_ms")
    TRACKING_MS_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_SELECTION_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_EXPANSION_MS_FIELD_NUMBER: _ClassVar[int]
    JOINT_OPTIMIZATION_MS_FIELD_NUMBER: _ClassVar[int]
    PRIOR_MS_FIELD_NUMBER: _ClassVar[int]
    FINAL_ADJUSTMENT_MS_FIELD_NUMBER: _ClassVar[int]
    LOOP_DETECTION_MS_FIELD_NUMBER: _ClassVar[int]
    POSE_GRAPH_MS_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_ADJUSTMENT_MS_FIELD_NUMBER: _ClassVar[int]
    MAPPING_DEVICE_MS_FIELD_NUMBER: _ClassVar[int]
    MAPPING_WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    tracking_ms: float
    keyframe_selection_ms: float
    map_expansion_ms: float
    joint_optimization_ms: float
    prior_ms: float
    final_adjustment_ms: float
    loop_detection_ms: float
    pose_graph_ms: float
    global_adjustment_ms: float
    mapping_device_ms: float
    mapping_wait_ms: float
    def __init__(self, tracking_ms: _Optional[float] = ..., keyframe_selection_ms: _Optional[float] = ..., map_expansion_ms: _Optional[float] = ..., joint_optimization_ms: _Optional[float] = ..., prior_ms: _Optional[float] = ..., final_adjustment_ms: _Optional[float] = ..., loop_detection_ms: _Optional[float] = ..., pose_graph_ms: _Optional[float] = ..., global_adjustment_ms: _Optional[float] = ..., mapping_device_ms: _Optional[float] = ..., mapping_wait_ms: _Optional[float] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id", "session_token")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    session_token: str
    def __init__(self, session_id: _Optional[str] = ..., session_token: _Optional[str] = ...) -> None: ...

class ListSessionsRequest(_message.Message):
    __slots__ = ("page_size", "page_token")
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    page_size: int
    page_token: str
    def __init__(self, page_size: _Optional[int] = ..., page_token: _Optional[str] = ...) -> None: ...

class ListSessionsResponse(_message.Message):
    __slots__ = ("sessions", "next_page_token")
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[SessionInfo]
    next_page_token: str
    def __init__(self, sessions: _Optional[_Iterable[_Union[SessionInfo, _Mapping]]] = ..., next_page_token: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id", "session_token", "return_at_once")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    RETURN_AT_ONCE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    session_token: str
    return_at_once: bool
    def __init__(self, session_id: _Optional[str] = ..., session_token: _Optional[str] = ..., return_at_once: _Optional[bool] = ...) -> None: ...
