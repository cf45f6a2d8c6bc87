from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SchemaVersion(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SCHEMA_VERSION_UNSPECIFIED: _ClassVar[SchemaVersion]
    SCHEMA_VERSION_1: _ClassVar[SchemaVersion]
    SCHEMA_VERSION_2: _ClassVar[SchemaVersion]
    SCHEMA_VERSION_3: _ClassVar[SchemaVersion]
    SCHEMA_VERSION_CURRENT: _ClassVar[SchemaVersion]

class FitStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FIT_STATUS_UNSPECIFIED: _ClassVar[FitStatus]
    FIT_STATUS_FITTED: _ClassVar[FitStatus]
    FIT_STATUS_PREDICTED: _ClassVar[FitStatus]
    FIT_STATUS_ROLLED_BACK: _ClassVar[FitStatus]
    FIT_STATUS_TRIANGULATED: _ClassVar[FitStatus]
    FIT_STATUS_INCONSISTENT: _ClassVar[FitStatus]
    FIT_STATUS_SINGLE_VIEW: _ClassVar[FitStatus]

class KeypointEvidence(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    KEYPOINT_EVIDENCE_MISSING: _ClassVar[KeypointEvidence]
    KEYPOINT_EVIDENCE_MODEL: _ClassVar[KeypointEvidence]
    KEYPOINT_EVIDENCE_PREDICTED: _ClassVar[KeypointEvidence]
    KEYPOINT_EVIDENCE_MEASURED: _ClassVar[KeypointEvidence]
    KEYPOINT_EVIDENCE_SINGLE_VIEW: _ClassVar[KeypointEvidence]

class TrackState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRACK_STATE_UNSPECIFIED: _ClassVar[TrackState]
    TRACK_STATE_TENTATIVE: _ClassVar[TrackState]
    TRACK_STATE_CONFIRMED: _ClassVar[TrackState]
    TRACK_STATE_LOST: _ClassVar[TrackState]
SCHEMA_VERSION_UNSPECIFIED: SchemaVersion
SCHEMA_VERSION_1: SchemaVersion
SCHEMA_VERSION_2: SchemaVersion
SCHEMA_VERSION_3: SchemaVersion
SCHEMA_VERSION_CURRENT: SchemaVersion
FIT_STATUS_UNSPECIFIED: FitStatus
FIT_STATUS_FITTED: FitStatus
FIT_STATUS_PREDICTED: FitStatus
FIT_STATUS_ROLLED_BACK: FitStatus
FIT_STATUS_TRIANGULATED: FitStatus
FIT_STATUS_INCONSISTENT: FitStatus
FIT_STATUS_SINGLE_VIEW: FitStatus
KEYPOINT_EVIDENCE_MISSING: KeypointEvidence
KEYPOINT_EVIDENCE_MODEL: KeypointEvidence
KEYPOINT_EVIDENCE_PREDICTED: KeypointEvidence
KEYPOINT_EVIDENCE_MEASURED: KeypointEvidence
KEYPOINT_EVIDENCE_SINGLE_VIEW: KeypointEvidence
TRACK_STATE_UNSPECIFIED: TrackState
TRACK_STATE_TENTATIVE: TrackState
TRACK_STATE_CONFIRMED: TrackState
TRACK_STATE_LOST: TrackState

class Camera(_message.Message):
    __slots__ = ("name", "k", "dist", "r", "t", "width", "height")
    NAME_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    DIST_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    name: str
    k: _containers.RepeatedScalarFieldContainer[float]
    dist: _containers.RepeatedScalarFieldContainer[float]
    r: _containers.RepeatedScalarFieldContainer[float]
    t: _containers.RepeatedScalarFieldContainer[float]
    width: int
    height: int
    def __init__(self, name: _Optional[str] = ..., k: _Optional[_Iterable[float]] = ..., dist: _Optional[_Iterable[float]] = ..., r: _Optional[_Iterable[float]] = ..., t: _Optional[_Iterable[float]] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class CameraRig(_message.Message):
    __slots__ = ("schema_version", "cameras")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    cameras: _containers.RepeatedCompositeFieldContainer[Camera]
    def __init__(self, schema_version: _Optional[int] = ..., cameras: _Optional[_Iterable[_Union[Camera, _Mapping]]] = ...) -> None: ...

class BoundingBox(_message.Message):
    __slots__ = ("x0", "y0", "x1", "y1")
    X0_FIELD_NUMBER: _ClassVar[int]
    Y0_FIELD_NUMBER: _ClassVar[int]
    X1_FIELD_NUMBER: _ClassVar[int]
    Y1_FIELD_NUMBER: _ClassVar[int]
    x0: float
    y0: float
    x1: float
    y1: float
    def __init__(self, x0: _Optional[float] = ..., y0: _Optional[float] = ..., x1: _Optional[float] = ..., y1: _Optional[float] = ...) -> None: ...

class Detection2D(_message.Message):
    __slots__ = ("keypoints", "bbox", "descriptor", "source_index")
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_FIELD_NUMBER: _ClassVar[int]
    SOURCE_INDEX_FIELD_NUMBER: _ClassVar[int]
    keypoints: _containers.RepeatedScalarFieldContainer[float]
    bbox: BoundingBox
    descriptor: _containers.RepeatedScalarFieldContainer[float]
    source_index: int
    def __init__(self, keypoints: _Optional[_Iterable[float]] = ..., bbox: _Optional[_Union[BoundingBox, _Mapping]] = ..., descriptor: _Optional[_Iterable[float]] = ..., source_index: _Optional[int] = ...) -> None: ...

class View(_message.Message):
    __slots__ = ("camera", "detections")
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    camera: str
    detections: _containers.RepeatedCompositeFieldContainer[Detection2D]
    def __init__(self, camera: _Optional[str] = ..., detections: _Optional[_Iterable[_Union[Detection2D, _Mapping]]] = ...) -> None: ...

class MultiViewFrame(_message.Message):
    __slots__ = ("frame_index", "timestamp_ns", "views", "rejected")
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    frame_index: int
    timestamp_ns: int
    views: _containers.RepeatedCompositeFieldContainer[View]
    rejected: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, frame_index: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., views: _Optional[_Iterable[_Union[View, _Mapping]]] = ..., rejected: _Optional[_Iterable[str]] = ...) -> None: ...

class SkeletonDefinition(_message.Message):
    __slots__ = ("schema_version", "model_name", "joint_names", "parents", "rest_offsets", "keypoint_names", "keypoint_layout", "track_id", "revision", "betas", "num_betas", "num_expression", "keypoint_valid")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    PARENTS_FIELD_NUMBER: _ClassVar[int]
    REST_OFFSETS_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_LAYOUT_FIELD_NUMBER: _ClassVar[int]
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    REVISION_FIELD_NUMBER: _ClassVar[int]
    BETAS_FIELD_NUMBER: _ClassVar[int]
    NUM_BETAS_FIELD_NUMBER: _ClassVar[int]
    NUM_EXPRESSION_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_VALID_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    model_name: str
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    parents: _containers.RepeatedScalarFieldContainer[int]
    rest_offsets: _containers.RepeatedScalarFieldContainer[float]
    keypoint_names: _containers.RepeatedScalarFieldContainer[str]
    keypoint_layout: str
    track_id: int
    revision: int
    betas: _containers.RepeatedScalarFieldContainer[float]
    num_betas: int
    num_expression: int
    keypoint_valid: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, schema_version: _Optional[int] = ..., model_name: _Optional[str] = ..., joint_names: _Optional[_Iterable[str]] = ..., parents: _Optional[_Iterable[int]] = ..., rest_offsets: _Optional[_Iterable[float]] = ..., keypoint_names: _Optional[_Iterable[str]] = ..., keypoint_layout: _Optional[str] = ..., track_id: _Optional[int] = ..., revision: _Optional[int] = ..., betas: _Optional[_Iterable[float]] = ..., num_betas: _Optional[int] = ..., num_expression: _Optional[int] = ..., keypoint_valid: _Optional[_Iterable[bool]] = ...) -> None: ...

class FitQuality(_message.Message):
    __slots__ = ("reprojection_body_px", "reprojection_hands_px", "reprojection_face_px", "views_used", "iterations", "converged", "status")
    REPROJECTION_BODY_PX_FIELD_NUMBER: _ClassVar[int]
    REPROJECTION_HANDS_PX_FIELD_NUMBER: _ClassVar[int]
    REPROJECTION_FACE_PX_FIELD_NUMBER: _ClassVar[int]
    VIEWS_USED_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    reprojection_body_px: float
    reprojection_hands_px: float
    reprojection_face_px: float
    views_used: int
    iterations: int
    converged: bool
    status: FitStatus
    def __init__(self, reprojection_body_px: _Optional[float] = ..., reprojection_hands_px: _Optional[float] = ..., reprojection_face_px: _Optional[float] = ..., views_used: _Optional[int] = ..., iterations: _Optional[int] = ..., converged: _Optional[bool] = ..., status: _Optional[_Union[FitStatus, str]] = ...) -> None: ...

class StageLatency(_message.Message):
    __slots__ = ("stage", "duration_ns")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    DURATION_NS_FIELD_NUMBER: _ClassVar[int]
    stage: str
    duration_ns: int
    def __init__(self, stage: _Optional[str] = ..., duration_ns: _Optional[int] = ...) -> None: ...

class BodyFrame(_message.Message):
    __slots__ = ("session_id", "track_id", "frame_index", "timestamp_ns", "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose", "betas", "expression", "transl", "keypoints3d", "local_rotations", "root_translation", "quality", "latency", "skeleton_revision", "track_state", "keypoint_evidence")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_ORIENT_FIELD_NUMBER: _ClassVar[int]
    BODY_POSE_FIELD_NUMBER: _ClassVar[int]
    LEFT_HAND_POSE_FIELD_NUMBER: _ClassVar[int]
    RIGHT_HAND_POSE_FIELD_NUMBER: _ClassVar[int]
    JAW_POSE_FIELD_NUMBER: _ClassVar[int]
    LEYE_POSE_FIELD_NUMBER: _ClassVar[int]
    REYE_POSE_FIELD_NUMBER: _ClassVar[int]
    BETAS_FIELD_NUMBER: _ClassVar[int]
    EXPRESSION_FIELD_NUMBER: _ClassVar[int]
    TRANSL_FIELD_NUMBER: _ClassVar[int]
    KEYPOINTS3D_FIELD_NUMBER: _ClassVar[int]
    LOCAL_ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    ROOT_TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    LATENCY_FIELD_NUMBER: _ClassVar[int]
    SKELETON_REVISION_FIELD_NUMBER: _ClassVar[int]
    TRACK_STATE_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_EVIDENCE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    track_id: int
    frame_index: int
    timestamp_ns: int
    global_orient: _containers.RepeatedScalarFieldContainer[float]
    body_pose: _containers.RepeatedScalarFieldContainer[float]
    left_hand_pose: _containers.RepeatedScalarFieldContainer[float]
    right_hand_pose: _containers.RepeatedScalarFieldContainer[float]
    jaw_pose: _containers.RepeatedScalarFieldContainer[float]
    leye_pose: _containers.RepeatedScalarFieldContainer[float]
    reye_pose: _containers.RepeatedScalarFieldContainer[float]
    betas: _containers.RepeatedScalarFieldContainer[float]
    expression: _containers.RepeatedScalarFieldContainer[float]
    transl: _containers.RepeatedScalarFieldContainer[float]
    keypoints3d: _containers.RepeatedScalarFieldContainer[float]
    local_rotations: _containers.RepeatedScalarFieldContainer[float]
    root_translation: _containers.RepeatedScalarFieldContainer[float]
    quality: FitQuality
    latency: _containers.RepeatedCompositeFieldContainer[StageLatency]
    skeleton_revision: int
    track_state: TrackState
    keypoint_evidence: bytes
    def __init__(self, session_id: _Optional[str] = ..., track_id: _Optional[int] = ..., frame_index: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., global_orient: _Optional[_Iterable[float]] = ..., body_pose: _Optional[_Iterable[float]] = ..., left_hand_pose: _Optional[_Iterable[float]] = ..., right_hand_pose: _Optional[_Iterable[float]] = ..., jaw_pose: _Optional[_Iterable[float]] = ..., leye_pose: _Optional[_Iterable[float]] = ..., reye_pose: _Optional[_Iterable[float]] = ..., betas: _Optional[_Iterable[float]] = ..., expression: _Optional[_Iterable[float]] = ..., transl: _Optional[_Iterable[float]] = ..., keypoints3d: _Optional[_Iterable[float]] = ..., local_rotations: _Optional[_Iterable[float]] = ..., root_translation: _Optional[_Iterable[float]] = ..., quality: _Optional[_Union[FitQuality, _Mapping]] = ..., latency: _Optional[_Iterable[_Union[StageLatency, _Mapping]]] = ..., skeleton_revision: _Optional[int] = ..., track_state: _Optional[_Union[TrackState, str]] = ..., keypoint_evidence: _Optional[bytes] = ...) -> None: ...

class PersonAssociation(_message.Message):
    __slots__ = ("track_id", "detection_index")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    DETECTION_INDEX_FIELD_NUMBER: _ClassVar[int]
    track_id: int
    detection_index: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, track_id: _Optional[int] = ..., detection_index: _Optional[_Iterable[int]] = ...) -> None: ...

class UnassignedDetections(_message.Message):
    __slots__ = ("camera", "detection_index")
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    DETECTION_INDEX_FIELD_NUMBER: _ClassVar[int]
    camera: str
    detection_index: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, camera: _Optional[str] = ..., detection_index: _Optional[_Iterable[int]] = ...) -> None: ...

class Associations(_message.Message):
    __slots__ = ("frame_index", "timestamp_ns", "cameras", "people", "unassigned")
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    PEOPLE_FIELD_NUMBER: _ClassVar[int]
    UNASSIGNED_FIELD_NUMBER: _ClassVar[int]
    frame_index: int
    timestamp_ns: int
    cameras: _containers.RepeatedScalarFieldContainer[str]
    people: _containers.RepeatedCompositeFieldContainer[PersonAssociation]
    unassigned: _containers.RepeatedCompositeFieldContainer[UnassignedDetections]
    def __init__(self, frame_index: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., cameras: _Optional[_Iterable[str]] = ..., people: _Optional[_Iterable[_Union[PersonAssociation, _Mapping]]] = ..., unassigned: _Optional[_Iterable[_Union[UnassignedDetections, _Mapping]]] = ...) -> None: ...

class ReasonCount(_message.Message):
    __slots__ = ("reason", "count")
    REASON_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    reason: str
    count: int
    def __init__(self, reason: _Optional[str] = ..., count: _Optional[int] = ...) -> None: ...

class QueueDepth(_message.Message):
    __slots__ = ("queue", "depth", "capacity")
    QUEUE_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    CAPACITY_FIELD_NUMBER: _ClassVar[int]
    queue: str
    depth: int
    capacity: int
    def __init__(self, queue: _Optional[str] = ..., depth: _Optional[int] = ..., capacity: _Optional[int] = ...) -> None: ...

class StageLatencyStats(_message.Message):
    __slots__ = ("stage", "p50_ns", "p99_ns", "max_ns", "samples")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    P50_NS_FIELD_NUMBER: _ClassVar[int]
    P99_NS_FIELD_NUMBER: _ClassVar[int]
    MAX_NS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    stage: str
    p50_ns: int
    p99_ns: int
    max_ns: int
    samples: int
    def __init__(self, stage: _Optional[str] = ..., p50_ns: _Optional[int] = ..., p99_ns: _Optional[int] = ..., max_ns: _Optional[int] = ..., samples: _Optional[int] = ...) -> None: ...

class PipelineStats(_message.Message):
    __slots__ = ("session_id", "timestamp_ns", "frames_in", "frames_processed", "frames_dropped", "dropped_by_reason", "rejected_by_reason", "queues", "latency", "window_ns", "tracked_people", "frames_per_second")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_IN_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    DROPPED_BY_REASON_FIELD_NUMBER: _ClassVar[int]
    REJECTED_BY_REASON_FIELD_NUMBER: _ClassVar[int]
    QUEUES_FIELD_NUMBER: _ClassVar[int]
    LATENCY_FIELD_NUMBER: _ClassVar[int]
    WINDOW_NS_FIELD_NUMBER: _ClassVar[int]
    TRACKED_PEOPLE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PER_SECOND_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    timestamp_ns: int
    frames_in: int
    frames_processed: int
    frames_dropped: int
    dropped_by_reason: _containers.RepeatedCompositeFieldContainer[ReasonCount]
    rejected_by_reason: _containers.RepeatedCompositeFieldContainer[ReasonCount]
    queues: _containers.RepeatedCompositeFieldContainer[QueueDepth]
    latency: _containers.RepeatedCompositeFieldContainer[StageLatencyStats]
    window_ns: int
    tracked_people: int
    frames_per_second: float
    def __init__(self, session_id: _Optional[str] = ..., timestamp_ns: _Optional[int] = ..., frames_in: _Optional[int] = ..., frames_processed: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., dropped_by_reason: _Optional[_Iterable[_Union[ReasonCount, _Mapping]]] = ..., rejected_by_reason: _Optional[_Iterable[_Union[ReasonCount, _Mapping]]] = ..., queues: _Optional[_Iterable[_Union[QueueDepth, _Mapping]]] = ..., latency: _Optional[_Iterable[_Union[StageLatencyStats, _Mapping]]] = ..., window_ns: _Optional[int] = ..., tracked_people: _Optional[int] = ..., frames_per_second: _Optional[float] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("schema_version", "session_id", "start_time_ns", "streamcap_version", "rig", "body_model", "config_json", "source", "world_up", "keypoint_layout")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    START_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    STREAMCAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    RIG_FIELD_NUMBER: _ClassVar[int]
    BODY_MODEL_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    WORLD_UP_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_LAYOUT_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session_id: str
    start_time_ns: int
    streamcap_version: str
    rig: CameraRig
    body_model: str
    config_json: str
    source: str
    world_up: _containers.RepeatedScalarFieldContainer[float]
    keypoint_layout: str
    def __init__(self, schema_version: _Optional[int] = ..., session_id: _Optional[str] = ..., start_time_ns: _Optional[int] = ..., streamcap_version: _Optional[str] = ..., rig: _Optional[_Union[CameraRig, _Mapping]] = ..., body_model: _Optional[str] = ..., config_json: _Optional[str] = ..., source: _Optional[str] = ..., world_up: _Optional[_Iterable[float]] = ..., keypoint_layout: _Optional[str] = ...) -> None: ...
